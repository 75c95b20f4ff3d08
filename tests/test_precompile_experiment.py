"""Parallel precompilation of a run's graphs (``i2ris_torch.experiment.precompile``): the jobs a
config needs, workers that keep exactly the traces the run then loads, the same numbers, and
the entry point's ``--compile-workers``."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import pytest

from i2ris_torch.config import load_config
from i2ris_torch.experiment import (
    CompileJob,
    CompileReport,
    _job_report,
    compile_jobs,
    make_run_dir,
    precompile,
    precompiled,
    run_experiment,
)
from i2ris_torch.results import TIMING_COLUMNS

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
# One compiled MPPI (small graphs: M = 16, H = 3) on 2 episodes per batch, timed at B = 1.
TINY = [
    "experiment.num_points=6",
    "experiment.repeats=2",
    "experiment.timing_episodes=1",
    "experiment.references=[horizontal_oval]",
    "experiment.seeds=[99]",
    "experiment.controllers=[{name: MPPI, type: mppi, feedback: estimate, target: preview}]",
    "experiment.tensorboard=false",
    "experiment.figures=false",
    "mppi.num_samples=16",
    "mppi.horizon=3",
    "mppi.compile=true",
]


def test_compile_jobs_of_the_tuned_config():
    cfg = load_config(ROOT / "configs" / "tuned.yaml")
    exp = cfg.experiment
    episodes = len(exp.references) * exp.repeats
    # The MPC's graphs first (they take longest), larger batches first.
    assert compile_jobs(cfg) == [
        CompileJob("MPC", episodes, exp.threads),
        CompileJob("MPC", 1, exp.timing_threads),
        CompileJob("MPPI", episodes, exp.threads),
        CompileJob("MPPI", 1, exp.timing_threads),
    ]


def test_compile_jobs_follow_compile_switches_timing_and_duplicates(monkeypatch):
    cfg = load_config(SMOKE)  # both controllers eager
    assert compile_jobs(cfg) == []
    cfg = load_config(SMOKE, ["mpc.compile=true", "experiment.timing_episodes=0"])
    assert compile_jobs(cfg) == [CompileJob("MPC", 4, 1)]
    # A spec's own override switches compilation on for it alone.
    cfg = load_config(SMOKE, [
        "experiment.controllers=[{name: A, type: mppi, overrides: {compile: true}}, "
        "{name: B, type: mppi}]",
    ])
    assert [j.controller for j in compile_jobs(cfg)] == ["A", "A"]
    # paper.yaml's MPPI and MPPI+estimate differ only in what the loop feeds back: one set
    # of graphs. A different target shape or setting makes graphs of its own.
    cfg = load_config(SMOKE, [
        "mppi.compile=true", "experiment.timing_episodes=0",
        "experiment.controllers=[{name: A, type: mppi, feedback: measurement}, "
        "{name: B, type: mppi, feedback: estimate, identifier_input: estimate}, "
        "{name: C, type: mppi, target: preview}, "
        "{name: D, type: mppi, overrides: {num_samples: 32}}]",
    ])
    assert [j.controller for j in compile_jobs(cfg)] == ["A", "C", "D"]
    # One episode per batch on the timing threads: the batch and timing runs share graphs.
    cfg = load_config(SMOKE, ["mppi.compile=true", "experiment.references=[star]",
                              "experiment.repeats=1"])
    assert compile_jobs(cfg) == [CompileJob("MPPI", 1, 1)]
    # Nothing a worker could hand over: no trace cache, or CUDA graphs (per process).
    assert compile_jobs(load_config(SMOKE, ["mppi.compile=true",
                                            "mppi.compile_mode=reduce-overhead"])) == []
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    assert compile_jobs(load_config(SMOKE, ["mppi.compile=true"])) == []


def test_precompile_rejects_bad_arguments():
    cfg = load_config(SMOKE, TINY)
    with pytest.raises(ValueError, match="workers"):
        precompile(cfg, 0)
    with pytest.raises(ValueError, match="steps"):
        precompile(cfg, 1, steps=0)
    assert precompile(load_config(SMOKE), 2) == []  # nothing compiled, nothing started


def test_a_failed_job_is_reported_not_raised(tmp_path, monkeypatch):
    monkeypatch.setenv("I2RIS_TORCH_CACHE_DIR", str(tmp_path))
    cfg = load_config(SMOKE, TINY)
    (report,) = precompile(cfg, 1, jobs=[CompileJob("nope", 1, 1)])
    assert report.job == CompileJob("nope", 1, 1)
    assert report.error is not None and "ValueError" in report.error and "'nope'" in report.error
    assert not precompiled(cfg)  # explicit jobs never write the config's marker


def test_a_worker_that_died_is_reported_with_its_exit_code_and_last_line(tmp_path):
    job = CompileJob("MPPI", 1, 1)
    log = tmp_path / "0.log"
    log.write_text("Traceback (most recent call last):\n  ...\nMemoryError\n\n")
    report = _job_report(job, -9, tmp_path / "missing.json", log)
    assert report.job == job and math.isnan(report.seconds)
    assert report.error == "worker exited with code -9: MemoryError"
    assert _job_report(job, 1, tmp_path / "missing.json", tmp_path / "no.log").error == \
        "worker exited with code 1"
    result = tmp_path / "0.json"
    result.write_text('{"seconds": 2.5, "error": null}')
    assert _job_report(job, 0, result, log) == CompileReport(job, 2.5, None)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_precompiled_traces_are_loaded_by_the_run_with_the_same_numbers(tmp_path, monkeypatch):
    traces = tmp_path / "traces"
    monkeypatch.setenv("I2RIS_TORCH_CACHE_DIR", str(traces))  # the workers inherit it
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")
    cfg = load_config(SMOKE, TINY)
    jobs = compile_jobs(cfg)
    assert jobs == [CompileJob("MPPI", 2, 1), CompileJob("MPPI", 1, 1)]
    assert not precompiled(cfg)

    reports = precompile(cfg, 2)
    assert [r.job for r in reports] == jobs
    assert all(r.error is None and r.seconds > 0 for r in reports), reports
    assert precompiled(cfg)
    kept = {p.name: p.stat().st_mtime_ns for p in traces.glob("*.bin")}
    assert len(kept) == 2  # one MPPI step graph per batch size

    res = run_experiment(cfg, make_run_dir(tmp_path, "precompiled"))
    # The run traced nothing itself: a retrace would have replaced or added a file.
    assert {p.name: p.stat().st_mtime_ns for p in traces.glob("*.bin")} == kept

    # The same numbers as a run that traces its graphs in its own process.
    monkeypatch.setenv("I2RIS_TORCH_CACHE_DIR", str(tmp_path / "own"))
    own = run_experiment(cfg, make_run_dir(tmp_path, "own"))
    assert len(list((tmp_path / "own").glob("*.bin"))) == 2
    a, b = _rows(res.run_dir / "results.csv"), _rows(own.run_dir / "results.csv")
    assert len(a) == len(b) == 2
    for ra, rb in zip(a, b, strict=True):
        assert {k: v for k, v in ra.items() if k not in TIMING_COLUMNS} == \
            {k: v for k, v in rb.items() if k not in TIMING_COLUMNS}


def test_run_experiment_precompiles_with_compile_workers(tmp_path, monkeypatch):
    monkeypatch.setenv("I2RIS_TORCH_CACHE_DIR", str(tmp_path / "traces"))
    cfg = load_config(SMOKE, TINY)
    res = run_experiment(cfg, make_run_dir(tmp_path, "run"), compile_workers=1)
    assert [r.job for r in res.compile_reports] == compile_jobs(cfg)
    assert all(r.error is None for r in res.compile_reports)
    assert len(_rows(res.run_dir / "results.csv")) == 2


def test_cli_rejects_a_bad_worker_count(tmp_path):
    out = subprocess.run(
        [sys.executable, str(ROOT / "eval" / "run.py"), str(SMOKE), "--compile-workers", "two",
         "--no-progress"], cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )
    assert out.returncode == 2
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--compile-workers" in lines[0] and "'two'" in lines[0]
    assert not (tmp_path / "runs").exists()
