"""Bad input to the eval scripts (``eval/bench_*.py``, ``oracle_bound.py``,
``check_determinism.py``, ``ablation_mppi.py``): one line on stderr naming the argument,
exit 2, and no measurement before the check (a long run must not end in a failed write).

Every script runs in-process through its ``main(argv)``; the functions that would start the
work are replaced by ones that raise :class:`Measured`, so a check that comes too late shows
up as that exception instead of a benchmark run.
"""

from __future__ import annotations

import functools
import importlib.util
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import torch

import i2ris_torch.factory
import i2ris_torch.sim
from i2ris_torch.models.rbf import RBFIdentifier
from i2ris_torch.trajectories import reference_trajectory

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"  # 30 points, two references, CPU


class Measured(Exception):
    """Raised where a script would start measuring."""


def _measured(*args: Any, **kwargs: Any) -> None:
    raise Measured


@functools.cache
def _script(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"eval_{name}", ROOT / "eval" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(autouse=True)
def _keep_threads():
    # The scripts set torch's thread count for their timing; the test process keeps its own.
    before = torch.get_num_threads()
    yield
    if torch.get_num_threads() != before:
        torch.set_num_threads(before)


def _one_line_error(capsys: pytest.CaptureFixture[str], *words: str) -> None:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err, err
    for w in words:
        assert w in err, err


def _config(tmp_path: Path, old: str, new: str) -> str:
    """smoke.yaml with one line changed."""
    text = SMOKE.read_text()
    assert old in text
    path = tmp_path / "cfg.yaml"
    path.write_text(text.replace(old, new))
    return str(path)


def _no_work(name: str, monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    """The script with what starts its work replaced by :func:`_measured`."""
    module = _script(name)
    if name == "bench_mppi":
        for attr in ("_measure", "_ab"):
            monkeypatch.setattr(module, attr, _measured)
        monkeypatch.setattr(module.subprocess, "run", _measured)  # the per-thread children
    elif name == "bench_mpc":
        monkeypatch.setattr(RBFIdentifier, "pretrained", _measured)  # its first step
    elif name == "bench_throughput":
        monkeypatch.setattr(i2ris_torch.factory, "build_loop", _measured)
        monkeypatch.setattr(i2ris_torch.sim, "simulate", _measured)
    elif name == "oracle_bound":
        monkeypatch.setattr(module, "simulate", _measured)
    elif name == "check_determinism":
        monkeypatch.setattr(torch, "compile", _measured)
        monkeypatch.setattr(module, "distinct", _measured)
    elif name == "ablation_mppi":
        for attr in ("run_row", "time_rows", "_update"):
            monkeypatch.setattr(module, attr, _measured)
    return module


# The arguments that reach each script's output check (the rest at their defaults).
OUT_SCRIPTS = {
    "bench_mppi": [],
    "bench_mpc": [],
    "bench_throughput": ["--config", str(SMOKE)],
    "oracle_bound": [str(SMOKE)],
    "check_determinism": [],
}


@pytest.mark.parametrize("kind", ["folder", "below a file"])
@pytest.mark.parametrize("name", list(OUT_SCRIPTS))
def test_bad_out_fails_before_any_measurement(name, kind, tmp_path, monkeypatch, capsys):
    main = _no_work(name, monkeypatch).main
    if kind == "folder":
        out = tmp_path / "results"
        out.mkdir()
    else:
        (tmp_path / "a_file").write_text("x")
        out = tmp_path / "a_file" / "out.json"
    assert main([*OUT_SCRIPTS[name], "--out", str(out)]) == 2
    _one_line_error(capsys, f"--out {out}")
    assert not out.exists() or not any(out.iterdir())  # nothing written


def test_bench_mpc_steps_limited_by_the_reference(monkeypatch, capsys, tmp_path):
    module = _no_work("bench_mpc", monkeypatch)
    # Step k targets point k + 1 of the reference: the last step can target the last point.
    ref = reference_trajectory("horizontal_oval", module.REF_POINTS)
    assert len(ref[module.MAX_STEPS:module.MAX_STEPS + 1]) == 1
    out = str(tmp_path / "mpc.json")
    assert module.main(["--steps", str(module.MAX_STEPS + 1), "--out", out]) == 2
    _one_line_error(capsys, f"--steps {module.MAX_STEPS + 1}", f"at most {module.MAX_STEPS}")
    with pytest.raises(Measured):  # the largest valid count gets to the work
        module.main(["--steps", str(module.MAX_STEPS), "--out", out])


def test_bench_mpc_batch_scored_against_ipopt_must_be_odd(monkeypatch, capsys, tmp_path):
    module = _no_work("bench_mpc", monkeypatch)
    out = str(tmp_path / "mpc.json")
    for batch in ("4", "1"):
        assert module.main(["--batch", batch, "--out", out]) == 2
        _one_line_error(capsys, f"--batch {batch}")
    with pytest.raises(Measured):  # no IPOPT gap, any batch times fine
        module.main(["--batch", "4", "--no-casadi", "--out", out])


def test_bench_mpc_floor_evaluates_the_line_search_trials():
    """The floor times the values that the solver's own line search computes: the same rows
    and trial steps (all of them, every iteration), and, on the relaxation's map, the same
    values with ``theta=None`` as with the motor angles the solver passes."""
    from i2ris_torch.config import ControlLimits, MPCConfig
    from i2ris_torch.control.cost import QuadraticCost
    from i2ris_torch.control.mpc import GradientMPC
    from i2ris_torch.control.optim import PARALLEL_STEPS

    module = _script("bench_mpc")
    ident = RBFIdentifier.pretrained()
    ident.reset(3)
    ctrl = GradientMPC(ident, MPCConfig(horizon=4, compile=False), QuadraticCost(0.2, 0.6, 17.0),
                       limits=ControlLimits())
    ctrl.reset(3)
    x = torch.tensor([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]])
    theta = torch.tensor([[0.1, -0.2], [0.0, 0.3], [-0.4, 0.2]])
    targets = ctrl.expand_target(x, torch.full((3, 2), 2.0)).contiguous()
    calls: list[tuple[Any, ...]] = []
    own = ctrl._row_values

    def record(Xt, *args):
        out = own(Xt, *args)
        calls.append((Xt.clone(), args, out))
        return out

    ctrl._row_values = record
    ctrl(x, torch.full((3, 2), 2.0), theta=theta)  # a solve: its line search's value calls
    T = len(PARALLEL_STEPS)
    solver = [c for c in calls if c[0].shape[1] == T and c[1][-1] is False]
    assert solver, [tuple(c[0].shape) for c in calls]
    Xt, args, out = solver[0]
    assert tuple(Xt.shape) == (6, T, 4) and args[-2] is True  # every row, every trial step
    assert torch.allclose(own(Xt, x, targets, None, True, False), out, rtol=1e-6, atol=0)

    calls.clear()
    trials, call = module.trial_values_us(ctrl, x, targets, repeats=2)
    assert trials > 0 and call > 0
    bench = [(tuple(c[0].shape), c[1][2:]) for c in calls]
    assert bench and all(b == ((6, T, 4), (None, True, False)) for b in bench), bench


def test_bench_throughput_steps_limited_by_the_config(monkeypatch, capsys, tmp_path):
    main = _no_work("bench_throughput", monkeypatch).main
    out = str(tmp_path / "t.json")
    # smoke.yaml: 30 points = the start, 5 warm-up steps and at most 24 timed steps.
    for steps in ("100", "25"):
        assert main(["--config", str(SMOKE), "--steps", steps, "--out", out]) == 2
        _one_line_error(capsys, f"--steps {steps}", "num_points 30", "at most 24")
    with pytest.raises(Measured):
        main(["--config", str(SMOKE), "--steps", "24", "--out", out])


def test_bench_throughput_config_too_short_for_the_warm_up(monkeypatch, capsys, tmp_path):
    main = _no_work("bench_throughput", monkeypatch).main
    cfg = _config(tmp_path, "num_points: 30", "num_points: 6")
    assert main(["--config", cfg, "--steps", "1", "--out", str(tmp_path / "t.json")]) == 2
    _one_line_error(capsys, f"--config {cfg}", "num_points 6")


@pytest.mark.parametrize("device", ["foo", "cuda:7"])
def test_bench_throughput_unusable_device(device, monkeypatch, capsys, tmp_path):
    if device.startswith("cuda") and torch.cuda.device_count() > 7:
        pytest.skip("that GPU exists here")
    main = _no_work("bench_throughput", monkeypatch).main
    cfg = _config(tmp_path, "  repeats: 2\n", f"  repeats: 2\n  device: '{device}'\n")
    assert main(["--config", cfg, "--out", str(tmp_path / "t.json")]) == 2
    _one_line_error(capsys, "experiment.device")


def test_oracle_bound_diagnose_and_device(monkeypatch, capsys, tmp_path):
    main = _no_work("oracle_bound", monkeypatch).main
    out = str(tmp_path / "o.json")
    assert main([str(SMOKE), "--diagnose", "-1", "--out", out]) == 2
    _one_line_error(capsys, "--diagnose -1")
    assert main([str(SMOKE), "--diagnose", "3", "--out", out]) == 2  # two references
    _one_line_error(capsys, "--diagnose 3", "only 2 references")
    cfg = _config(tmp_path, "  repeats: 2\n", "  repeats: 2\n  device: cuda\n")
    assert main([cfg, "--out", out]) == 2
    _one_line_error(capsys, "experiment.device 'cuda'", "CPU only")
    with pytest.raises(Measured):
        main([str(SMOKE), "--diagnose", "2", "--out", out])


def test_check_determinism_bad_config_fails_before_compiling(monkeypatch, capsys, tmp_path):
    main = _no_work("check_determinism", monkeypatch).main
    missing = tmp_path / "none.yaml"
    assert main(["--config", str(missing), "--out", str(tmp_path / "d.json")]) == 2
    _one_line_error(capsys, "--config", str(missing))


@pytest.fixture
def ablation(monkeypatch, tmp_path) -> ModuleType:
    module = _no_work("ablation_mppi", monkeypatch)
    # Its results files, so that a run that got too far would not touch eval/results.
    monkeypatch.setattr(module, "OUT_JSON", tmp_path / "ablation.json")
    monkeypatch.setattr(module, "OUT_MD", tmp_path / "ablation.md")
    return module


@pytest.mark.parametrize(("argv", "words"), [
    (["tune", "--threads", "0"], ["--threads 0"]),
    (["tune", "--repeats", "0"], ["--repeats 0"]),
    (["final", "--repeats", "-1"], ["--repeats -1"]),
    (["final", "--suites", "foo"], ["--suites foo", "paper, gen"]),
    (["final", "--suites", "paper,foo"], ["--suites paper,foo", "paper, gen"]),
    (["tune", "--rows", "tuned,nope"], ["--rows tuned,nope", "['nope']"]),
])
def test_ablation_bad_arguments(ablation, argv, words, capsys, tmp_path):
    assert ablation.main([*argv, "--rows", "tuned"] if "--rows" not in argv else argv) == 2
    _one_line_error(capsys, *words)
    assert not (tmp_path / "ablation.md").exists()


@pytest.mark.parametrize(("stage", "repeats"), [("tune", 2), ("final", 5)])
def test_ablation_repeats_default_when_not_given(ablation, stage, repeats, monkeypatch):
    seen = []

    def run_row(name: str, seeds: tuple[int, ...], reps: int, refs: tuple[str, ...]) -> None:
        seen.append(reps)
        raise Measured

    monkeypatch.setattr(ablation, "run_row", run_row)
    with pytest.raises(Measured):
        ablation.main([stage, "--rows", "tuned", "--force"])
    assert seen == [repeats]


def test_bench_mppi_failed_child_is_one_line_and_keeps_the_other_rows(tmp_path, monkeypatch,
                                                                      capsys):
    """One thread count's child fails: its error line, the other's rows written, exit 1."""
    import json
    import subprocess

    module = _script("bench_mppi")
    real_run = subprocess.run  # also what platform.processor() calls

    def child(cmd: list[str], *args: Any, **kwargs: Any) -> subprocess.CompletedProcess[str]:
        if "--child" not in cmd:
            return real_run(cmd, *args, **kwargs)
        threads = cmd[cmd.index("--threads") + 1]
        if threads == "1":
            return subprocess.CompletedProcess(cmd, 3)
        row = {"model": "identifier", "threads": int(threads), "B": 1, "M": 4, "H": 2,
               "eager": {"us": 2.0}, "compiled": {"us": 1.0, "compiled": True,
                                                  "first_call_s": 0.1},
               "rollout_alone": {"us": 0.5}, "pytorch_mppi": None}
        Path(cmd[cmd.index("--out") + 1]).write_text(json.dumps([row]))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(module.subprocess, "run", child)
    out = tmp_path / "b.json"
    rc = module.main(["--threads", "1,2", "--models", "identifier", "--cases", "1x4x2",
                      "--no-peer", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "error: the 1-thread measurement failed (exit 3)" in err, err
    written = json.loads(out.read_text())
    assert [r["threads"] for r in written["rows"]] == [2] and written["failed_threads"] == [1]


def test_error_line_is_the_type_and_first_line():
    from i2ris_torch.results import error_line

    assert error_line(MemoryError("out of memory\nat line 3")) == "MemoryError: out of memory"
    assert error_line(RuntimeError("")) == "RuntimeError: "
    assert error_line(ValueError("x" * 500)) == "ValueError: " + "x" * 300


def test_plot_plant_draws_the_shipped_plant(tmp_path):
    """train/plot_plant.py end to end on the shipped data and plant (it read the motor range
    from a config field that had moved, and failed on every run)."""
    spec = importlib.util.spec_from_file_location("train_plot_plant",
                                                  ROOT / "train" / "plot_plant.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = module.draw(None, tmp_path / "plant.png")
    assert out.is_file() and out.stat().st_size > 10_000


@pytest.mark.parametrize("args", [["--num-points", "1"], ["--out", "{tmp}"],
                                  ["--out", "{tmp}/figure.xyz"], ["--out", "{tmp}/figure"]],
                         ids=["one point", "a folder", "unknown format", "no suffix"])
def test_plot_references_checks_its_arguments_first(tmp_path, capsys, args):
    """One line and exit 2 before anything is drawn; matplotlib wrote `<name>.png` for a name
    without a suffix, and the script reported the name."""
    spec = importlib.util.spec_from_file_location("train_plot_references",
                                                  ROOT / "train" / "plot_references.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main([a.format(tmp=tmp_path) for a in args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("plot_references: --") and "\n" not in err
    assert list(tmp_path.iterdir()) == []


@pytest.fixture
def run_script(monkeypatch) -> ModuleType:
    """eval/run.py with the run and the graph compilation replaced by :func:`_measured`."""
    import i2ris_torch.experiment

    for attr in ("run_experiment", "precompile"):
        monkeypatch.setattr(i2ris_torch.experiment, attr, _measured)
    return _script("run")


RUN_FAST = ["--compile-workers", "0", "--batch-processes", "1", "--no-progress"]


@pytest.mark.parametrize("below", [False, True], ids=["a file", "below a file"])
def test_run_root_that_is_a_file_is_named(below, run_script, tmp_path, capsys):
    """``--root`` naming a file was `error: [Errno 20] Not a directory: '<file>/smoke-…'`."""
    afile = tmp_path / "two.csv"
    afile.write_text("x")
    root = afile / "runs" if below else afile
    assert run_script.main([str(SMOKE), "--root", str(root), *RUN_FAST]) == 2
    _one_line_error(capsys, f"--root {root}: {afile} is a file, not a folder")


def test_run_non_utf8_csv_reference_names_the_file(run_script, tmp_path, capsys):
    """The message named the config key but not the CSV: `'utf-8' codec can't decode …`."""
    bad = tmp_path / "bin.csv"
    bad.write_bytes(b"pitch,yaw\n\xa3\xff,1\n")
    cfg = _config(tmp_path, "references: [horizontal_oval, star]", f"references: ['{bad}']")
    assert run_script.main([cfg, "--root", str(tmp_path / "runs"), *RUN_FAST]) == 2
    _one_line_error(capsys, f"{cfg}: experiment.references: {bad}: cannot read the reference CSV",
                    "utf-8")
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("study", ["a/b", "../up", "a\\b", ".."])
def test_tune_study_must_be_a_plain_name(study, tmp_path, monkeypatch, capsys):
    """``--study a/b`` made the nested folder <root>/study-a/b (RunConfig.name's rule)."""
    pytest.importorskip("optuna")
    import i2ris_torch.tuning

    monkeypatch.setattr(i2ris_torch.tuning, "run_study", _measured)
    main = _script("tune").main
    space = tmp_path / "space.yaml"
    space.write_text("mppi.temperature: {low: 0.1, high: 1.0, log: true}\n")
    root = tmp_path / "studies"
    assert main([str(SMOKE), "--space", str(space), "--study", study, "--root", str(root),
                 "--trials", "1", "--no-progress"]) == 2
    _one_line_error(capsys, f"--study {study!r}: must be a plain folder name")
    assert not root.exists()


def test_fit_hysteresis_plant_constant_data_names_the_file(tmp_path, capsys):
    """Constant motor angles: numpy's RuntimeWarning, then `inputs must have shape (n, d) with
    n >= 2, got (0, 1)` naming no file."""
    import warnings

    spec = importlib.util.spec_from_file_location("train_fit_hysteresis_plant",
                                                  ROOT / "train" / "fit_hysteresis_plant.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    data = tmp_path / "const.csv"
    data.write_text("time_s,theta_pitch_rad,theta_yaw_rad,pitch_deg,yaw_deg\n"
                    + "".join(f"{0.1 * k:.1f},0.0,0.0,0.0,0.0\n" for k in range(40)))
    out = tmp_path / "asset"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert module.main(["--data", str(data), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err == (f"fit_hysteresis_plant: {data}: theta_pitch_rad is constant over all 40 "
                   "rows: the data has no sweep segments to fit the hysteresis on\n")
    assert not out.exists()


def test_oracle_bound_runs_the_experiments_batch_layout(monkeypatch):
    """One batch per seed of every reference x repeat, as eval/run.py's (one batch per
    reference gave every reference the same noise draws, none the run's but the first's)."""
    from i2ris_torch.config import load_config
    from i2ris_torch.experiment import BatchRunner

    module = _script("oracle_bound")
    calls: list[tuple[torch.Tensor, torch.Tensor]] = []
    real = module.simulate

    def recording(plant, controller, reference, **kwargs):
        calls.append((reference, kwargs["theta0"]))
        return real(plant, controller, reference, **kwargs)

    monkeypatch.setattr(module, "simulate", recording)
    cfg = load_config(SMOKE, ["experiment.num_points=6", "experiment.seeds=[3, 4]"])
    runner = BatchRunner(cfg)
    oracle = module.PlantOracle(runner.setup.plant, limits=cfg.limits)
    rows = module._episodes(runner.setup.plant, oracle, runner.setup.references,
                            cfg.experiment, cfg.experiment.repeats)
    assert len(calls) == 2  # one batch per seed
    # The run's layout (its references in the run dtype, here float64 for the plant).
    expected = torch.stack([torch.as_tensor(runner.setup.references[n], dtype=torch.float64)
                            for n, _ in runner.layout])
    for reference, theta0 in calls:
        assert torch.equal(reference, expected)
        assert torch.equal(theta0, runner.theta0.double())
    assert [(r["reference"], r["repeat"]) for r in rows[:len(runner.layout)]] == runner.layout
