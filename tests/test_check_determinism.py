"""``eval/check_determinism.py``: its counter and its argument checks (the compiled cases
themselves are measured by running the script, docs/method.md §11 trap 15)."""

from __future__ import annotations

import hashlib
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
    (["--experiment", "1"], "--experiment 1"),
    (["--experiment-steps", "0"], "--experiment-steps 0"),
    (["--experiment", "2"], "--experiment needs --config"),
    (["--child-experiment", "0"], "--child-experiment needs --config"),
    (["--experiment", "2", "--config", str(SMOKE), "--experiment-steps", "30"],
     "--experiment-steps 30"),  # smoke.yaml: 30 points, 29 control steps
    (["--child-experiment", "2", "--config", str(SMOKE)], "--child-experiment 2"),
])
def test_bad_experiment_arguments_name_the_argument(script, argv, named, capsys, tmp_path):
    assert script.main([*argv, "--out", str(tmp_path / "det.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and named in err
    assert not (tmp_path / "det.json").exists()


def _hash(U: torch.Tensor) -> str:
    return hashlib.sha1(U.cpu().numpy().tobytes()).hexdigest()[:16]


def test_experiment_hashes_are_those_of_the_experiments_own_controls(script):
    from i2ris_torch.config import load_config
    from i2ris_torch.experiment import BatchRunner

    cfg = load_config(SMOKE)
    index = [c.name for c in cfg.experiment.controllers].index("MPC")
    two = script.experiment_hashes(cfg, index, 2)
    runner = BatchRunner(cfg)
    control = runner.run(index, cfg.experiment.seeds[0]).control  # (B, S, D), the whole loop
    assert list(two) == [f"{ref}/{rep}" for ref, rep in runner.layout]
    assert two == {f"{ref}/{rep}": _hash(control[b, :2].contiguous())
                   for b, (ref, rep) in enumerate(runner.layout)}
    assert script.experiment_hashes(cfg, index, 1) == {
        f"{ref}/{rep}": _hash(control[b, :1].contiguous())
        for b, (ref, rep) in enumerate(runner.layout)}


class _Done:
    def __init__(self, returncode: int, stdout: str, stderr: str = "") -> None:
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def _fake_children(script, monkeypatch, answer):
    """``subprocess.run`` with ``answer(cmd)`` for the harness's child runs (other calls,
    e.g. platform.processor()'s own, go to the real one); the child commands seen."""
    real_run, seen = script.subprocess.run, []

    def run(cmd, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        if "--child-experiment" in cmd:
            seen.append(list(cmd))
            return answer(cmd)
        return real_run(cmd, *args, **kwargs)

    monkeypatch.setattr(script.subprocess, "run", run)
    return seen


def test_experiment_counts_the_processes_and_names_the_episodes_that_differ(
        script, monkeypatch, tmp_path, capsys):
    from i2ris_torch.config import load_config

    cfg = load_config(SMOKE)
    runs = iter([{"a/0": "1", "b/0": "2"}, {"a/0": "1", "b/0": "3"}, {"a/0": "1", "b/0": "2"}]
                * len(cfg.experiment.controllers))
    seen = _fake_children(script, monkeypatch, lambda cmd: _Done(0, json.dumps(next(runs))))
    out = tmp_path / "det.json"
    assert script.main(["--config", str(SMOKE), "--experiment", "3", "--experiment-steps", "4",
                        "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["controller"] for r in rows] == [c.name for c in cfg.experiment.controllers]
    assert [r["distinct"] for r in rows] == [2] * len(rows)
    assert all(r["episodes_that_differ"] == ["b/0"] for r in rows)
    assert all(r["most_distinct_in_one_episode"] == 2 for r in rows)
    assert "b/0" in capsys.readouterr().out
    # Three fresh processes per controller, each told its controller and the steps.
    assert len(seen) == 3 * len(rows)
    for i, cmd in enumerate(seen):
        assert cmd[cmd.index("--child-experiment") + 1] == str(i // 3)
        assert cmd[cmd.index("--experiment-steps") + 1] == "4"
        assert cmd[cmd.index("--config") + 1] == str(SMOKE)


def test_a_failed_child_is_one_line_and_keeps_the_other_controllers_rows(
        script, monkeypatch, tmp_path, capsys):
    def answer(cmd):  # noqa: ANN001, ANN202
        if cmd[cmd.index("--child-experiment") + 1] == "0":
            return _Done(1, "", "Traceback ...\nRuntimeError: boom")
        return _Done(0, json.dumps({"a/0": "1"}))

    _fake_children(script, monkeypatch, answer)
    out = tmp_path / "det.json"
    assert script.main(["--config", str(SMOKE), "--experiment", "2", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.count("error:") == 1 and "MPPI" in err
    rows = json.loads(out.read_text())["rows"]
    assert rows[0]["error"] == "RuntimeError: boom" and "0 of 2" in rows[0]["of"]
    assert rows[1]["distinct"] == 1 and rows[1]["episodes_that_differ"] == []


@pytest.mark.parametrize("config", [None, "configs/tuned.yaml", "configs/paper.yaml"])
def test_identifier_is_the_same_in_every_process(script, config):
    """The cases' problem must not depend on the process: paper.yaml's ``rbf.init: random``
    draws w0 ~ N(0, I), which an unseeded reset took from the global generator (two builds
    in one process then differ as two processes did)."""
    from i2ris_torch.config import load_config

    cfg = None if config is None else load_config(Path(__file__).resolve().parents[1] / config)
    torch.manual_seed(0)
    first = script.identifier(cfg, 3).weights.clone()
    torch.manual_seed(1)  # another global state, as in another process
    assert torch.equal(script.identifier(cfg, 3).weights, first)
