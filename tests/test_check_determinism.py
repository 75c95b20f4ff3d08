"""``eval/check_determinism.py``: its counter and its argument checks (the compiled cases
themselves are measured by running the script, docs/method.md §11 trap 15)."""

from __future__ import annotations

import importlib.util
import itertools
import json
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


SMOKE = Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml"


@pytest.mark.parametrize("argv,named", [
    (["--experiment", "-1"], "--experiment -1"),
    (["--experiment-steps", "0"], "--experiment-steps 0"),
    (["--experiment", "2"], "--experiment needs --config"),
])
def test_bad_experiment_arguments_name_the_argument(script, argv, named, capsys):
    assert script.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and named in err


def test_experiment_hashes_cover_every_episode_and_the_steps_asked_for(script):
    from i2ris_torch.config import load_config
    from i2ris_torch.experiment import BatchRunner

    cfg = load_config(SMOKE)
    index = [c.name for c in cfg.experiment.controllers].index("MPC")
    one = script.experiment_hashes(cfg, index, 1)
    layout = BatchRunner(cfg).layout
    assert list(one) == [f"{ref}/{rep}" for ref, rep in layout]
    assert one == script.experiment_hashes(cfg, index, 1)  # eager: the same bits again
    two = script.experiment_hashes(cfg, index, 2)
    assert all(two[e] != one[e] for e in one)  # the second step's controls are hashed too


def test_experiment_counts_the_processes_and_names_the_episodes_that_differ(
        script, monkeypatch, tmp_path, capsys):
    from i2ris_torch.config import load_config

    cfg = load_config(SMOKE)
    runs = iter([{"a/0": "1", "b/0": "2"}, {"a/0": "1", "b/0": "3"}, {"a/0": "1", "b/0": "2"}]
                * len(cfg.experiment.controllers))

    class Done:
        def __init__(self) -> None:
            self.returncode, self.stdout, self.stderr = 0, json.dumps(next(runs)), ""

    real_run = script.subprocess.run

    def run(cmd, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        if "--child-experiment" in cmd:
            return Done()
        return real_run(cmd, *args, **kwargs)  # e.g. platform.processor()'s own call

    monkeypatch.setattr(script.subprocess, "run", run)
    args = script.argparse.Namespace(config=str(SMOKE), experiment=3, experiment_steps=1)
    out = tmp_path / "det.json"
    assert script.write_experiment(cfg, args, out) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["distinct"] for r in rows] == [2] * len(rows)
    assert all(r["episodes_that_differ"] == ["b/0"] for r in rows)
    assert all(r["most_distinct_in_one_episode"] == 2 for r in rows)
    assert "b/0" in capsys.readouterr().out
