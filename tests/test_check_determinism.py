"""``eval/check_determinism.py``: its counter and its argument checks (the compiled cases
themselves are measured by running the script, docs/method.md §11 trap 15)."""

from __future__ import annotations

import importlib.util
import itertools
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "eval" / "check_determinism.py"


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("check_determinism", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_distinct_counts_bit_patterns(script):
    x = torch.linspace(0.0, 1.0, 7)
    assert script.distinct(lambda i: x * 3.0, 20) == 1
    flip = itertools.cycle([0.0, 1e-7])  # a 1-ulp-scale change is a new result
    assert script.distinct(lambda i: x + next(flip), 20) == 2


def test_padded_keeps_values_and_fills_behind(script):
    x = torch.arange(6.0).view(2, 3)
    v = script.padded(x, 1e6)
    assert torch.equal(v, x) and v.shape == x.shape
    whole = torch.empty(0).set_(v.untyped_storage(), 0, (6 + 64,), (1,))
    assert whole[6:].eq(1e6).all()


@pytest.mark.parametrize("flag", ["--calls", "--batch", "--horizon"])
def test_bad_counts_name_the_argument(script, flag, capsys):
    assert script.main([flag, "0"]) == 2  # a bad argument exits 2, as argparse's own
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{flag} 0" in err


def test_bad_process_count_names_the_argument(script, capsys):
    assert script.main(["--processes", "-1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--processes -1" in err


def test_bad_trial_gradients_is_rejected(script, capsys):
    with pytest.raises(SystemExit) as err:
        script.main(["--trial-gradients", "some"])
    assert err.value.code == 2 and "--trial-gradients" in capsys.readouterr().err
