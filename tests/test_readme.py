"""The README's Python examples run as written, in order, in one namespace."""

from __future__ import annotations

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_python_examples_run():
    blocks = _python_blocks()
    assert len(blocks) >= 3, "the README lost its Python examples"
    namespace: dict = {}
    for i, block in enumerate(blocks):
        exec(compile(block, f"README.md[python block {i}]", "exec"), namespace)  # noqa: S102
    # What the examples claim about shapes and values holds.
    s = namespace["s"]
    assert s.measurement.shape == (4, 2) and torch.isfinite(s.measurement).all()
    res = namespace["res"]
    assert res.u.shape == (1, 2) and res.U.shape == (1, 10, 2)
    assert (res.u.abs() > 0).all()  # a 5 deg target needs a motor increment
    ratio = namespace["sim"].rmse / namespace["sim"].noise_floor
    assert ratio.shape == (1, 2) and torch.isfinite(ratio).all()


def test_readme_test_command_is_what_ci_runs():
    ci = (README.parent / ".ci" / "run").read_text()
    command = 'pip install -e ".[dev]" && ruff check . && mypy && python -m pytest'
    assert command in README.read_text()
    assert command.replace("pip install -e", "pip install -q -e") in ci
