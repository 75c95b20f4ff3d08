"""Hyperparameter studies (i2ris_torch/tuning.py, eval/tune.py): search-space validation,
seeded reproducibility, outputs, pruning, the trial budget over several workers, a worker
killed mid-trial, Ctrl-C and bad input."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

pytest.importorskip("optuna")

from i2ris_torch import tuning  # noqa: E402
from i2ris_torch.config import ConfigError, load_config  # noqa: E402
from i2ris_torch.experiment import ExperimentResult  # noqa: E402
from i2ris_torch.types import DOF_NAMES  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SMOKE = str(ROOT / "configs" / "smoke.yaml")
SPACE = str(ROOT / "configs" / "spaces" / "smoke.yaml")
FAST = [
    "experiment.num_points=10",
    "experiment.repeats=1",
    "experiment.references=[star]",
    "mppi.compile=false",
    "mpc.max_iterations=5",
]
# Trials of about a second, so that a signal lands inside one.
SLOW = [*FAST, "experiment.num_points=25"]


def _sets(overrides: list[str]) -> list[str]:
    return [a for o in overrides for a in ("--set", o)]


def _tune_main():
    spec = importlib.util.spec_from_file_location("tune_script", ROOT / "eval" / "tune.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def _states(db: Path) -> list[tuple[int, str, int]]:
    """(number, state, number of params) per trial, read straight from the SQLite file."""
    try:
        con = sqlite3.connect(db, timeout=10)
        try:
            return con.execute(
                "select t.number, t.state, (select count(*) from trial_params p "
                "where p.trial_id = t.trial_id) from trials t order by t.number").fetchall()
        finally:
            con.close()
    except sqlite3.Error:
        return []


def _space(tmp_path: Path, text: str) -> str:
    path = tmp_path / "space.yaml"
    path.write_text(text)
    return str(path)


# --------------------------------------------------------------------------------------------
# Search space
# --------------------------------------------------------------------------------------------


def test_shipped_spaces_validate():
    tuned = str(ROOT / "configs" / "tuned.yaml")
    spec = load_config(tuned).experiment.controllers[0]
    entries = tuning.load_space(ROOT / "configs" / "spaces" / "mppi.yaml", tuned, (), spec)
    keys = {e.key for e in entries}
    assert {"mppi.noise_std", "mppi.horizon", "mppi.num_samples"} <= keys
    samples = next(e for e in entries if e.key == "mppi.num_samples")
    assert max(samples.choices) <= 1024
    assert tuning.load_space(SPACE, SMOKE, FAST)


@pytest.mark.parametrize("text, key, words", [
    ("mppi.noise: {low: 0.01, high: 0.1}", "mppi.noise", "did you mean 'mppi.noise_std'"),
    ("mppi.noise_std: {low: 0.05, high: 0.01}", "mppi.noise_std", "low must be < high"),
    ("mppi.noise_std: {low: 0.0, high: 0.1, log: true}", "mppi.noise_std", "log needs low > 0"),
    ("mppi.noise_std: {low: 0.01}", "mppi.noise_std", "missing high"),
    ("mppi.noise_std: {low: 0.01, high: 0.1, lg: true}", "mppi.noise_std",
     "unknown entry field 'lg'"),
    ("mppi.noise_std: {low: -0.01, high: 0.1}", "mppi.noise_std", "low -0.01 is out of range"),
    ("mppi.target_ess_fraction: {low: 0.1, high: 1.5}", "mppi.target_ess_fraction",
     "high 1.5 is out of range"),
    ("mppi.num_samples: {choices: [64, 0]}", "mppi.num_samples", "choice 0 is out of range"),
    ("mppi.sampling: {choices: [gaussian, randomwalk]}", "mppi.sampling", "choice 'randomwalk'"),
    ("mppi.horizon: {low: 5, high: 20, type: float}", "mppi.horizon", "use type: int"),
    ("mppi.sampling: {low: 1, high: 2}", "mppi.sampling", "give choices"),
    ("mpc.horizon: {low: 5, high: 20}", "mpc.horizon", "tunes nothing"),
    ("experiment.repeats: {low: 1, high: 3}", "experiment.repeats", "not tuned"),
    ("name: {choices: [a, b]}", "name", "is not a setting; it cannot be tuned"),
    # Valid for the schema, not for an evaluation run: every trial drawing it failed.
    ("noise.process_coeff: {choices: [0.0, 0.02]}", "noise.process_coeff",
     "choice 0.0 is out of range: must be > 0 for an evaluation run"),
    ("mppi.horizon: {low: 5, high: 20}\nmppi.horizon: {low: 5, high: 9}", "mppi.horizon",
     "duplicate key"),
])
def test_bad_space_names_file_and_key(tmp_path, text, key, words):
    path = _space(tmp_path, text)
    spec = load_config(SMOKE).experiment.controllers[0]  # MPPI
    with pytest.raises(ConfigError) as info:
        tuning.load_space(path, SMOKE, FAST, spec)
    assert info.value.key == key and info.value.path == path
    assert words in str(info.value) and str(info.value).startswith(f"{path}: {key}: ")


def test_space_numbers_as_yaml_reads_them_and_steps_that_fit(tmp_path):
    spec = load_config(SMOKE).experiment.controllers[0]
    # PyYAML reads 1e-3 (no dot) as a string; the config loader takes it as a number too.
    path = _space(tmp_path, "mppi.noise_std: {low: 1e-3, high: 5e-2, log: true}")
    (entry,) = tuning.load_space(path, SMOKE, FAST, spec)
    assert (entry.low, entry.high, entry.log) == (1e-3, 5e-2, True)
    path = _space(tmp_path, "mppi.noise_std: {low: 0.1, high: 0.3, step: 0.1}")
    assert tuning.load_space(path, SMOKE, FAST, spec)[0].step == 0.1
    # Optuna would shrink the range to [2, 2] with a warning only.
    path = _space(tmp_path, "mppi.num_samples: {low: 2, high: 10, step: 100}")
    with pytest.raises(ConfigError, match="high - low must be a multiple of step"):
        tuning.load_space(path, SMOKE, FAST, spec)


def test_cli_study_whose_every_trial_failed_exits_1(tmp_path, capsys, monkeypatch):
    from i2ris_torch import experiment

    def broken(*args, **kwargs):
        raise RuntimeError("no memory left")

    monkeypatch.setattr(experiment, "run_experiment", broken)
    rc = _tune_main()([SMOKE, "--space", SPACE, *_sets(FAST), "--trials", "2", "--out",
                       str(tmp_path / "study"), "--no-progress", "--no-plots"])
    err = capsys.readouterr().err
    assert rc == 1 and "every finished trial failed" in err and "no memory left" in err, err
    assert "Traceback" not in err


def test_cli_unforeseen_study_failure_is_one_line_exit_1(tmp_path, capsys, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("database is locked\nsecond line")

    monkeypatch.setattr(tuning, "run_study", broken)
    rc = _tune_main()([SMOKE, "--space", SPACE, *_sets(FAST), "--trials", "1", "--out",
                       str(tmp_path / "study"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("error: RuntimeError: database is locked (finished trials kept in")


def test_space_shadowed_by_controller_overrides(tmp_path):
    path = _space(tmp_path, "mppi.num_samples: {choices: [32, 64]}")
    cfg = load_config(SMOKE, [*FAST, "experiment.controllers=[{name: M, type: mppi, "
                                      "overrides: {num_samples: 128}}]"])
    with pytest.raises(ConfigError, match="shadowed by the overrides of controller 'M'"):
        tuning.load_space(path, SMOKE, FAST, cfg.experiment.controllers[0])


def test_cli_bad_input_is_one_line_exit_2(tmp_path, capsys):
    main = _tune_main()
    bad_space = _space(tmp_path, "mppi.horizon: {low: 20, high: 5}")
    cases = [
        ([SMOKE, "--space", bad_space], f"{bad_space}: mppi.horizon: low must be < high"),
        ([SMOKE, "--space", SPACE, "--storage", "notadb://x"], "--storage notadb://x"),
        ([SMOKE, "--space", SPACE, "--controller", "MPPX"], "did you mean 'MPPI'"),
        ([SMOKE, "--space", SPACE, "--set", "mppi.horizn=3"], "did you mean 'mppi.horizon'"),
        ([SMOKE, "--space", str(tmp_path / "none.yaml")], "search space file not found"),
        ([SMOKE, "--space", SPACE, "--heartbeat", "10000000000"], "--heartbeat must be <="),
    ]
    for argv, words in cases:
        rc = main([*argv, "--out", str(tmp_path / "study"), "--no-progress"])
        err = capsys.readouterr().err
        assert rc == 2, argv
        assert err.count("\n") == 1 and words in err and "Traceback" not in err, err
    assert not (tmp_path / "study").exists()  # nothing was created for bad input


# --------------------------------------------------------------------------------------------
# Studies in this process
# --------------------------------------------------------------------------------------------


def _setup(out: Path, **kwargs) -> tuning.StudySetup:
    args = {"overrides": FAST, "controller": "MPPI", "out": out, "n_trials": 3, "seed": 7}
    args.update(kwargs)
    return tuning.prepare_study(SMOKE, args.pop("space", SPACE), **args)


def test_a_folder_left_before_its_marker_is_taken_up_again(tmp_path):
    """A Ctrl-C while the study's database was being made left a folder with only study.db,
    which the same command then refused as "not a study folder"."""
    out = tmp_path / "study"
    _setup(out)
    (out / "tuning.yaml").unlink()
    (out / "tuning.yaml.123.tmp").write_text("half")
    setup = _setup(out)
    assert (out / "tuning.yaml").is_file() and setup.study_dir == str(out)
    (out / "stray.txt").write_text("a user's file")
    (out / "tuning.yaml").unlink()
    with pytest.raises(tuning.TuningError, match="not a study folder"):
        _setup(out)


def test_a_copied_study_folder_is_taken_up_where_it_is(tmp_path):
    """The marker names the default storage by its absolute path: a copied folder was
    refused as holding another storage, though its study.db came along."""
    out = tmp_path / "study"
    tuning.run_study(_setup(out, n_trials=1), plots=False)
    copy = tmp_path / "moved" / "study"
    shutil.copytree(out, copy)
    setup = _setup(copy, n_trials=2)
    assert setup.storage == f"sqlite:///{(copy / 'study.db').resolve()}"
    tuning.run_study(setup, plots=False)
    before, after = _csv(out / "study.csv"), _csv(copy / "study.csv")
    assert len(before) == 1 and len(after) == 2  # the copied trial counts in the budget
    assert after[0] == before[0]
    # A study on another storage whose folder holds a stray study.db is not taken for it
    # (it was, and started afresh in the stray file).
    ext, shared = tmp_path / "ext", tmp_path / "shared"
    shared.mkdir()
    tuning.run_study(_setup(ext, n_trials=1, storage=f"sqlite:///{shared / 'study.db'}"),
                     plots=False)
    shutil.copy(out / "study.db", ext / "study.db")  # even a real study database
    with pytest.raises(tuning.TuningError, match="holds study"):
        _setup(ext)
    # A copy without its study.db still names the original's: refused, not started afresh.
    bare = tmp_path / "bare" / "study"
    shutil.copytree(out, bare)
    (bare / "study.db").unlink()
    with pytest.raises(tuning.TuningError, match="holds study"):
        _setup(bare)


def test_seeded_study_repeats_and_writes_outputs(tmp_path):
    first = tuning.run_study(_setup(tmp_path / "a"))
    second = tuning.run_study(_setup(tmp_path / "b"), plots=False)
    rows_a, rows_b = _csv(tmp_path / "a" / "study.csv"), _csv(tmp_path / "b" / "study.csv")
    keep = ["number", "state", "mppi.noise_std", "mppi.horizon", "mppi.num_samples",
            "worst_ratio", "mean_ratio"]
    assert [[r[k] for k in keep] for r in rows_a] == [[r[k] for k in keep] for r in rows_b]
    assert [r["number"] for r in rows_a] == ["0", "1", "2"]
    assert all(r["state"] == "COMPLETE" and float(r["duration_s"]) > 0 for r in rows_a)
    assert first.best_values == second.best_values and first.counts["complete"] == 3

    out = tmp_path / "a"
    best = min(rows_a, key=lambda r: (float(r["worst_ratio"]), float(r["mean_ratio"])))
    assert first.best_number == int(best["number"])
    cfg = load_config(out / "best.yaml")
    assert cfg.mppi.noise_std == float(best["mppi.noise_std"])
    assert cfg.mppi.horizon == int(best["mppi.horizon"])
    assert cfg == load_config(SMOKE, [*FAST, *tuning.trial_overrides(first.best_params)])
    assert cfg.experiment.seeds == (0,) and len(cfg.experiment.controllers) == 2
    assert (out / "optimization_history.png").is_file()
    summary = yaml.safe_load((out / "summary.yaml").read_text())
    assert summary["trials"]["complete"] == 3 and summary["trials"]["pruned"] == 0
    assert summary["tuning"] == {"references": ["star"], "seeds": [100, 101]}
    assert "param_importances.png" in summary["plots_skipped"]  # 3 trials: too few

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    runs = sorted((out / "tensorboard").iterdir())
    assert [r.name for r in runs] == ["trial_0000", "trial_0001", "trial_0002"]
    acc = EventAccumulator(str(runs[0]))
    acc.Reload()
    assert "tuning/worst_ratio_so_far" in acc.Tags()["scalars"]
    assert "_hparams_/session_start_info" in acc.summary_metadata

    # Rerunning the folder resumes: the budget counts every trial of the study.
    more = tuning.run_study(_setup(out, n_trials=4), plots=False)
    assert more.counts["total"] == 4
    assert [r["number"] for r in _csv(out / "study.csv")] == ["0", "1", "2", "3"]
    with pytest.raises(tuning.TuningError, match="different space"):
        _setup(out, space=_space(tmp_path, "mppi.noise_std: {low: 0.01, high: 0.02}"))

    # best.yaml is a full config run as eval/run.py runs it (--evaluate): every controller
    # of the base on the evaluation seeds, a standard run folder.
    result = tuning.evaluate_best(out)
    assert result.run_dir == out / "evaluation" and (result.run_dir / "results.csv").is_file()
    assert {r["seed"] for r in result.rows} == {0}
    assert {r["controller"] for r in result.rows} == {"MPPI", "MPC"}


def _fake_run_experiment(cfg, run_dir, **_kwargs):
    """A stand-in for run_experiment: ratios from the sampled settings, no simulation."""
    exp = cfg.experiment
    rows = []
    for ref in exp.references:
        offset = 0.1 * (ref == "star")
        for seed in exp.seeds:
            row = {"controller": exp.controllers[0].name, "reference": ref, "repeat": 0,
                   "seed": seed, "ms_per_step": 0.1 * cfg.mppi.num_samples / cfg.mppi.horizon,
                   "batched_us_per_episode_step": 1.0}
            for i, dof in enumerate(DOF_NAMES):
                row[f"ratio_{dof}"] = 1.0 + 30 * cfg.mppi.noise_std + offset + 0.01 * i
            rows.append(row)
    return ExperimentResult(Path(run_dir), rows)


def test_pruning_and_multi_objective(tmp_path, monkeypatch):
    import i2ris_torch.experiment as experiment

    monkeypatch.setattr(experiment, "run_experiment", _fake_run_experiment)
    two = [*FAST, "experiment.references=[horizontal_oval, star]"]
    summary = tuning.run_study(_setup(tmp_path / "p", overrides=two, n_trials=8,
                                      prune_startup=2))
    rows = _csv(tmp_path / "p" / "study.csv")
    pruned = [r for r in rows if r["state"] == "PRUNED"]
    assert pruned and summary.counts["pruned"] == len(pruned)
    refs = ["horizontal_oval", "star"]
    assert all(r["pruned_after"] == refs[int(r["last_step"])] for r in pruned)
    assert yaml.safe_load((tmp_path / "p" / "summary.yaml").read_text())["trials"]["pruned"] \
        == len(pruned)
    done = [r for r in rows if r["state"] == "COMPLETE"]
    for r in done:  # the objective: worst over references and DoFs of the mean ratio
        expected = 1.0 + 30 * float(r["mppi.noise_std"]) + 0.1 + 0.01
        assert float(r["worst_ratio"]) == pytest.approx(expected)
    assert {"optimization_history.png", "intermediate_values.png"} <= set(summary.plots)

    mo = tuning.run_study(_setup(tmp_path / "m", n_trials=5, multi_objective=True))
    rows = _csv(tmp_path / "m" / "study.csv")
    assert "ms_per_step" in rows[0] and mo.pareto
    assert {int(r["number"]) for r in rows if r["pareto"] == "True"} == set(mo.pareto)
    assert {"pareto_front.png", "param_importances.png"} <= set(mo.plots)
    assert mo.best_number in mo.pareto


# --------------------------------------------------------------------------------------------
# Processes: workers, a killed worker, Ctrl-C
# --------------------------------------------------------------------------------------------


def _command(out: Path, trials: int, overrides: list[str], *extra: str) -> list[str]:
    return [sys.executable, str(ROOT / "eval" / "tune.py"), SMOKE, "--space", SPACE,
            "--controller", "MPPI", "--trials", str(trials), "--out", str(out),
            "--no-progress", "--heartbeat", "1", *_sets(overrides), *extra]


def _start_and_wait_for_running_trial(cmd: list[str], db: Path) -> subprocess.Popen:
    """Start ``cmd``; return once a trial has completed and the next one runs its objective."""
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None:
        st = _states(db)
        if any(s == "COMPLETE" for _, s, _ in st) and st[-1][1] == "RUNNING" and st[-1][2]:
            return proc
        time.sleep(0.05)
    proc.kill()
    raise AssertionError(f"no running trial: {_states(db)} {proc.communicate()}")


def test_two_workers_share_the_budget(tmp_path):
    out = tmp_path / "w"
    summary = tuning.run_study(_setup(out, n_trials=4, workers=2), plots=False)
    st = _states(out / "study.db")
    assert [n for n, _, _ in st] == list(range(4))  # none lost, none duplicated
    assert all(s in ("COMPLETE", "PRUNED") for _, s, _ in st)
    rows = _csv(out / "study.csv")
    params = {json.dumps([r["mppi.noise_std"], r["mppi.horizon"], r["mppi.num_samples"]])
              for r in rows}
    assert len(rows) == 4 and len(params) == 4
    assert summary.counts["total"] == 4 and (out / "best.yaml").is_file()
    con = sqlite3.connect(out / "study.db")
    workers = con.execute("select distinct value_json from trial_user_attributes "
                          "where key = 'worker'").fetchall()
    con.close()
    assert len(workers) == 2  # both workers ran trials
    assert len(list((out / "tensorboard").iterdir())) == 4


def test_killed_worker_leaves_a_usable_study(tmp_path):
    out = tmp_path / "k"
    proc = _start_and_wait_for_running_trial(_command(out, 3, SLOW), out / "study.db")
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    killed = _states(out / "study.db")[-1][0]
    summary = tuning.run_study(_setup(out, overrides=SLOW, n_trials=3, heartbeat=1),
                               plots=False)
    st = _states(out / "study.db")
    assert [n for n, _, _ in st] == [0, 1, 2]
    assert dict((n, s) for n, s, _ in st)[killed] == "FAIL"
    assert all(s == "COMPLETE" for n, s, _ in st if n != killed)
    assert summary.counts == {"complete": 2, "pruned": 0, "fail": 1, "running": 0, "total": 3}


def _sigint_self() -> None:
    # raise_signal delivers to this (the main) thread at once; os.kill to the process may
    # land on another of its threads, and Python would then run the handler a little later.
    signal.raise_signal(signal.SIGINT)


@pytest.fixture
def python_sigint():
    """The Ctrl-C tests below need what a process started from a shell has: SIGINT at
    Python's own handler, not blocked on the main thread, and no held region left open.
    A test-run worker may have been handed another disposition; the tests would then pass a
    SIGINT to nothing and fail "DID NOT RAISE" (seen once in CI, not reproduced)."""
    held = tuning._HeldInterrupts
    assert held.depth == 0 and held.held is None, "an earlier test left a held region open"
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    mask = signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        if previous is not None:  # None: a handler not set from Python, nothing to restore
            signal.signal(signal.SIGINT, previous)


@pytest.mark.skipif(os.name != "posix", reason="SIGINT to this process")
@pytest.mark.usefixtures("python_sigint")
def test_ctrl_c_inside_a_storage_call_waits_for_the_call(tmp_path, monkeypatch):
    import optuna
    from sqlalchemy.orm import Session

    url = f"sqlite:///{tmp_path / 'study.db'}"
    with tuning._quiet_optuna():
        study = optuna.create_study(storage=tuning._atomic_storage_class()(url),
                                    study_name="s")
    commit, sent = Session.commit, []

    def interrupted_commit(self):
        if not sent:
            sent.append(1)
            _sigint_self()  # lands here, inside SQLAlchemy, before the write is committed
        return commit(self)

    monkeypatch.setattr(Session, "commit", interrupted_commit)
    with pytest.raises(KeyboardInterrupt), tuning._Interrupts() as interrupts:
        study.set_user_attr("x", 1)
    monkeypatch.undo()
    assert sent and interrupts.seen and tuning._HeldInterrupts.depth == 0
    # The write landed and left no lock behind: a new connection that waits at most 1 s
    # for the database can read and write it.
    fresh = optuna.storages.RDBStorage(url, engine_kwargs={"connect_args": {"timeout": 1}})
    again = optuna.load_study(study_name="s", storage=fresh)
    assert again.user_attrs == {"x": 1}
    again.set_user_attr("y", 2)


@pytest.mark.skipif(os.name != "posix", reason="SIGINT to this process")
@pytest.mark.usefixtures("python_sigint")
def test_held_ctrl_c_is_raised_where_the_region_ends_or_the_objective_starts():
    held = tuning._HeldInterrupts
    reached = []
    with pytest.raises(KeyboardInterrupt), tuning._Interrupts():
        with held.hold():
            with held.hold():
                _sigint_self()
                reached.append("inner")
            reached.append("outer")  # held until the outermost region ends
    assert reached == ["inner", "outer"]
    with pytest.raises(KeyboardInterrupt), tuning._Interrupts(), held.hold():
        _sigint_self()
        with held.passing():
            reached.append("objective")  # raised on entering the objective
    with pytest.raises(KeyboardInterrupt), tuning._Interrupts(), held.hold(), held.passing():
        _sigint_self()  # the objective itself is interrupted at once
        reached.append("objective")
    with pytest.raises(KeyboardInterrupt), tuning._Interrupts(), held.hold():
        _sigint_self()
        _sigint_self()  # a second Ctrl-C does not wait
        reached.append("second")
    assert reached == ["inner", "outer"] and held.depth == 0 and held.held is None


@pytest.mark.skipif(os.name != "posix", reason="SIGINT to this process")
@pytest.mark.usefixtures("python_sigint")
def test_ctrl_c_while_the_heartbeat_thread_starts_leaves_no_thread(tmp_path, monkeypatch):
    import threading

    from optuna.storages._heartbeat import HeartbeatThread

    def heartbeats() -> list[threading.Thread]:
        return [t for t in threading.enumerate() if "_record_heartbeat" in t.name]

    start = HeartbeatThread.start

    def interrupted_start(self):
        start(self)
        _sigint_self()  # after the thread started, before optimize's `with` block is entered

    setup = _setup(tmp_path / "h", n_trials=1, heartbeat=1)
    monkeypatch.setattr(HeartbeatThread, "start", interrupted_start)
    try:
        with pytest.raises(KeyboardInterrupt):
            tuning._work(setup, None, None, tensorboard=False)
        monkeypatch.undo()
        for t in heartbeats():
            t.join(timeout=5)
        assert not heartbeats()  # an orphaned one would keep the process from exiting
    finally:
        for t in heartbeats():  # without the fix: stop it by hand, or pytest never exits
            t._args[2].set()  # type: ignore[attr-defined]
    st = _states(tmp_path / "h" / "study.db")
    assert [s for _, s, _ in st] == ["FAIL"]
    user = tuning._load(setup, fresh=True).trials[0].user_attrs
    assert user["error"] == "interrupted"


def test_a_trial_an_interrupt_stopped_does_not_use_up_the_budget(tmp_path):
    """It counted as a failed trial, so "run the same command to resume" after a Ctrl-C ran
    nothing when the budget was reached; a trial that failed on its own still counts."""
    from optuna.trial import TrialState

    setup = _setup(tmp_path / "b", n_trials=2)
    study = tuning._load(setup, fresh=True)
    stopped = study.ask()
    stopped.set_user_attr("error", "interrupted")
    study.tell(stopped, state=TrialState.FAIL)
    assert tuning._count(study) == (1, 0)
    failed = study.ask()
    failed.set_user_attr("error", "ValueError: a ratio is not finite")
    study.tell(failed, state=TrialState.FAIL)
    assert tuning._count(study) == (2, 1)


@pytest.mark.skipif(os.name != "posix", reason="SIGINT to a subprocess")
def test_ctrl_c_keeps_finished_trials_and_exits_130(tmp_path):
    out = tmp_path / "i"
    proc = _start_and_wait_for_running_trial(_command(out, 50, SLOW), out / "study.db")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err
    st = _states(out / "study.db")
    assert st[-1][1] == "FAIL" and all(s == "COMPLETE" for _, s, _ in st[:-1])
    rows = _csv(out / "study.csv")
    assert len(rows) == len(st) and rows[-1]["error"] == "interrupted"
    assert (out / "best.yaml").is_file()
