"""The README's Python examples run as written, in order, in one namespace."""

from __future__ import annotations

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_python_examples_run(tmp_path, monkeypatch):
    # Run where the examples' relative paths (configs/, the runs/ folder they make) resolve
    # without writing into the repository.
    (tmp_path / "configs").symlink_to(README.parent / "configs")
    monkeypatch.chdir(tmp_path)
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
    run_dir = namespace["result"].run_dir
    assert (tmp_path / run_dir).parent == tmp_path / "runs"
    assert (tmp_path / run_dir / "results.csv").is_file()


def test_readme_test_command_is_what_ci_runs():
    ci = (README.parent / ".ci" / "run").read_text()
    command = 'pip install -e ".[dev]" && ruff check . && mypy && python -m pytest'
    assert command in README.read_text()
    assert command.replace("pip install -e", "pip install -q -e") in ci


def test_design_examples_run_and_close_the_loop():
    """docs/design.md's extension examples (a controller, a plant, an adaptive model) run as
    written and together track a reference (before, the controller example's last line
    raised a TypeError: ``Solution`` is a type alias, not a constructor)."""
    from i2ris_torch import MPPI, GradientMPC, MPCConfig, MPPIConfig
    from i2ris_torch.config import ControlLimits
    from i2ris_torch.sim import simulate

    design = README.parent / "docs" / "design.md"
    blocks = re.findall(r"```python\n(.*?)```", design.read_text(), flags=re.S)
    assert len(blocks) >= 3, "docs/design.md lost its Python examples"
    namespace: dict = {}
    for i, block in enumerate(blocks):
        exec(compile(block, f"docs/design.md[python block {i}]", "exec"), namespace)  # noqa: S102
    ref = torch.linspace(0.0, 5.0, 15, dtype=torch.float64)[None, :, None].repeat(2, 1, 2)
    for make in (lambda m: namespace["RandomShooting"](m, ControlLimits(), horizon=5),
                 lambda m: MPPI(m, MPPIConfig(num_samples=64, horizon=5, sampling="gaussian",
                                              compile=False)),
                 lambda m: GradientMPC(m, MPCConfig(horizon=5, compile=False,
                                                    max_iterations=20))):
        model = namespace["AdaptiveGain"]().double()
        sim = simulate(namespace["LagPlant"](), make(model).double(), ref, identifier=model,
                       target="preview", plant_generator=torch.Generator().manual_seed(1),
                       control_generator=torch.Generator().manual_seed(2))
        error = sim.state - ref[:, 1:]
        assert torch.isfinite(error).all()
        assert error[:, -5:].abs().max() < 2.0  # on the 5 deg ramp's end, within the lag
