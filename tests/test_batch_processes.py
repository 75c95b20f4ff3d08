"""Batched runs in parallel processes (``run_experiment(..., batch_processes=N)``,
``python -m i2ris_torch.run_worker``): the same rows as one process, every control step
counted once, a failed worker's batch run by the caller, a clean stop on Ctrl-C, and the
entry point's ``--batch-processes``."""

from __future__ import annotations

import csv
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import i2ris_torch.experiment as experiment
from i2ris_torch.config import load_config
from i2ris_torch.experiment import (
    BatchRunner,
    RunInterrupted,
    batch_processes,
    make_run_dir,
    run_experiment,
)
from i2ris_torch.results import TIMING_COLUMNS

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
# Two eager controllers on two seeds: four batches of 2 references x 2 repeats.
SHORT = [
    "experiment.num_points=8",
    "experiment.repeats=2",
    "experiment.timing_episodes=1",
    "experiment.references=[horizontal_oval, star]",
    "experiment.seeds=[99, 5]",
    "experiment.tensorboard=false",
    "experiment.figures=false",
]


def _table(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "results.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def _children() -> set[int]:
    """Live child processes of this process (Linux)."""
    found: set[int] = set()
    for task in Path("/proc/self/task").iterdir():
        text = (task / "children").read_text().split()
        found.update(int(p) for p in text)
    return found


@pytest.fixture(scope="module")
def sequential(tmp_path_factory):
    cfg = load_config(SMOKE, SHORT)
    steps: list[int] = []
    run = run_experiment(cfg, make_run_dir(tmp_path_factory.mktemp("seq"), "seq"),
                         progress=steps.append)
    return cfg, _table(run.run_dir), sum(steps)


def test_parallel_batches_give_the_rows_of_one_process(sequential, tmp_path):
    cfg, rows, steps = sequential
    exp = cfg.experiment
    assert steps == len(exp.controllers) * len(exp.seeds) * (exp.num_points - 1)
    before = _children()
    seen: list[int] = []
    run = run_experiment(cfg, make_run_dir(tmp_path, "par"), progress=seen.append,
                         batch_processes=3)
    assert _table(run.run_dir) == rows  # same numbers, in the config's order
    assert sum(seen) == steps  # every worker step reported once, on this thread
    assert run.worker_errors == []
    # Timing runs happened here: every first-seed row has its time per step.
    assert all(r["ms_per_step"] != "nan" for r in run.rows if r["seed"] == exp.seeds[0])
    assert _children() <= before  # no worker left behind


def test_a_failed_worker_batch_runs_in_the_caller(sequential, tmp_path, monkeypatch):
    cfg, rows, _ = sequential
    monkeypatch.setattr(experiment, "RUN_WORKER_COMMAND",
                        (sys.executable, "-c", "import sys; print('broken worker', "
                                               "file=sys.stderr); sys.exit(3)"))
    run = run_experiment(cfg, make_run_dir(tmp_path, "broken"), batch_processes=2)
    assert _table(run.run_dir) == rows
    assert run.worker_errors
    assert all("exited with code 3: broken worker" in e for e in run.worker_errors)


def test_ctrl_c_stops_the_workers_and_keeps_finished_rows(sequential, tmp_path, monkeypatch):
    cfg, rows, _ = sequential
    real_run = BatchRunner.run
    calls = {"n": 0}

    def run(self, index, seed, on_step=None):  # noqa: ANN001, ANN202
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real_run(self, index, seed, on_step)

    monkeypatch.setattr(BatchRunner, "run", run)
    before = _children()
    run_dir = make_run_dir(tmp_path, "stop")
    with pytest.raises(RunInterrupted):
        run_experiment(cfg, run_dir, batch_processes=2)
    assert _children() <= before
    kept = _table(run_dir)
    assert kept and all(r in rows for r in kept)


def test_the_worker_answers_errors_and_rejects_bad_arguments(tmp_path):
    cfg = load_config(SMOKE, SHORT)
    pkl = tmp_path / "config.pkl"
    pkl.write_bytes(pickle.dumps(cfg))
    out = tmp_path / "r.pt"
    proc = subprocess.run(
        [sys.executable, "-m", "i2ris_torch.run_worker", str(pkl), "1"],
        input=f"7 99 {out}\n0 99 {out}\n", capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    answers = [ln for ln in proc.stdout.splitlines() if ln != "i2ris:step"]
    assert answers[0].startswith("i2ris:error IndexError")
    assert answers[1] == "i2ris:ok"
    assert proc.stdout.count("i2ris:step") == cfg.experiment.num_points - 1
    sim = BatchRunner.unpack(out)
    assert sim.state.shape == (4, cfg.experiment.num_points - 1, 2)
    bad = subprocess.run([sys.executable, "-m", "i2ris_torch.run_worker", str(pkl)],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "usage" in bad.stderr


def test_batch_processes_auto(monkeypatch):
    cfg = load_config(SMOKE, SHORT)  # 2 controllers x 2 seeds, experiment.threads = 1
    assert batch_processes(cfg, 2) == 2
    assert batch_processes(cfg, 16) == 4
    assert batch_processes(cfg, 1) == 1
    two = load_config(SMOKE, SHORT + ["experiment.threads=2"])
    assert batch_processes(two, 2) == 1
    assert batch_processes(two, 8) == 4
    # experiment.threads = 0 keeps torch's count: the processes must not oversubscribe.
    default = load_config(SMOKE, SHORT + ["experiment.threads=0"])
    monkeypatch.setattr(torch, "get_num_threads", lambda: 4)
    assert batch_processes(default, 8) == 2
    assert batch_processes(default, 2) == 1
    with pytest.raises(ValueError, match="batch_processes"):
        run_experiment(cfg, ".", batch_processes=0)


def test_cli_rejects_a_bad_batch_processes(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "eval" / "run.py"), str(SMOKE), "--batch-processes", "0",
         "--root", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "error: --batch-processes must be a whole number >= 1 or auto, got '0'"]


MARK = "I2RIS_TEST_RUN"


def _workers_running(mark: str) -> list[str]:
    """Command lines of live batch workers that inherited ``MARK=mark`` from the run under
    test, so that the runs of other tests (parallel pytest workers) are not counted."""
    found = []
    entry = f"{MARK}={mark}".encode()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            if "i2ris_torch.run_worker" not in cmd or "i2ris_batches_" not in cmd:
                continue
            if entry in (proc / "environ").read_bytes().split(b"\0"):
                found.append(cmd)
        except OSError:
            continue
    return found


def test_sigint_to_the_run_stops_its_workers(tmp_path):
    """SIGINT to the entry point alone (not its process group) while a worker runs a slow
    batch: exit 130, no traceback, only whole batches in results.csv, no worker left."""
    run_dir = tmp_path / "run"
    controllers = ("[{name: MPPI, type: mppi, feedback: estimate, target: preview}, "
                   "{name: MPPI-big, type: mppi, overrides: {num_samples: 20000}}]")
    cmd = [sys.executable, str(ROOT / "eval" / "run.py"), str(SMOKE), "--no-progress",
           "--out", str(run_dir), "--batch-processes", "2", "--compile-workers", "0",
           "--set", "experiment.num_points=30", "--set", "experiment.timing_episodes=0",
           "--set", "experiment.tensorboard=false", "--set", "experiment.figures=false",
           "--set", "experiment.seeds=[99]", "--set", f"experiment.controllers={controllers}"]
    import signal
    import time

    mark = str(tmp_path)
    with (tmp_path / "stderr").open("w") as err:
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=err,
                                env={**os.environ, MARK: mark})
        deadline = time.monotonic() + 120
        while (time.monotonic() < deadline and proc.poll() is None
               and not _workers_running(mark)):
            time.sleep(0.05)
        time.sleep(1.0)
        assert proc.poll() is None, "the run ended before it could be interrupted"
        assert _workers_running(mark), "no worker started within 120 s"
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=60)
    stderr = (tmp_path / "stderr").read_text()
    assert rc == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr
    time.sleep(0.5)
    assert _workers_running(mark) == []
    if (run_dir / "results.csv").is_file():
        rows = _table(run_dir)
        counts: dict[str, int] = {}
        for r in rows:
            counts[r["controller"]] = counts.get(r["controller"], 0) + 1
        assert set(counts.values()) <= {4}  # whole batches of 2 references x 2 repeats


def test_workers_that_cannot_start_leave_the_run_to_this_process(sequential, tmp_path,
                                                                  monkeypatch):
    cfg, rows, _ = sequential
    monkeypatch.setattr(experiment, "RUN_WORKER_COMMAND", (str(tmp_path / "no-such-python"),))
    run = run_experiment(cfg, make_run_dir(tmp_path, "nostart"), batch_processes=2)
    assert _table(run.run_dir) == rows
    assert len(run.worker_errors) == 1 and "workers did not start" in run.worker_errors[0]
