"""End to end: every shipped config runs (shortened), the run folder is complete, TensorBoard
event files read back with the expected tags and values, and the entry point's exit codes."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from i2ris_torch.config import load_config
from i2ris_torch.experiment import make_run_dir, run_experiment
from i2ris_torch.results import CSV_COLUMNS, TIMING_COLUMNS

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))
SHORT = [
    "experiment.num_points=8",
    "experiment.repeats=2",
    "experiment.timing_episodes=1",
    "experiment.references=[horizontal_oval, star]",
    "experiment.seeds=[99]",
    "mppi.compile=false",
    "mpc.compile=false",
    # The paper's 100 eager L-BFGS iterations took most of a shortened paper.yaml (1.4 s per
    # solve); 10, as in smoke.yaml, still run every part of the solver.
    "mpc.max_iterations=10",
    "experiment.tensorboard=false",
    "experiment.figures=false",
]


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_every_shipped_config_runs_shortened(path, tmp_path):
    cfg = load_config(path, SHORT)
    res = run_experiment(cfg, make_run_dir(tmp_path, cfg.name))
    rows = _rows(res.run_dir / "results.csv")
    assert len(rows) == len(cfg.experiment.controllers) * 2 * 2
    for row in rows:
        for key in CSV_COLUMNS:
            if key in ("controller", "reference"):
                continue
            if key == "ess_mean" and row["controller"].upper().startswith("MPC"):
                continue
            if key == "ms_per_step" and int(row["repeat"]) >= cfg.experiment.timing_episodes:
                continue  # only the first timing_episodes repeats are timed alone
            if key.startswith("ratio_") and float(row["floor_" + key[6:]]) == 0.0:
                # Undefined, reported as NaN: on the hysteresis plant a tip held exactly at
                # 0 deg inside the play band gets no process noise (Q = c|x| = 0) in a short
                # episode.
                assert math.isnan(float(row[key])), (path.name, key, row)
                continue
            assert math.isfinite(float(row[key])), (path.name, key, row)
        for dof in ("pitch", "yaw"):
            assert float(row[f"floor_{dof}"]) >= 0.0
    assert (res.run_dir / "results.md").read_text().startswith("# Results")
    assert load_config(res.run_dir / "config.yaml") == cfg


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    cfg = load_config(ROOT / "configs" / "smoke.yaml", ["experiment.num_points=12"])
    run_dir = make_run_dir(tmp_path_factory.mktemp("runs"), "smoke")
    return cfg, run_experiment(cfg, run_dir)


def test_run_folder_contents(smoke_run):
    cfg, res = smoke_run
    names = {p.name for p in res.run_dir.iterdir()}
    assert {"config.yaml", "results.csv", "results.md", "fig4.png"} <= names
    assert any(n.startswith("events.out.tfevents") for n in names)
    md = (res.run_dir / "results.md").read_text()
    assert "| Reference | Controller | RMSE pitch (deg)" in md and "p RMSE pitch" in md


def test_tensorboard_tags_and_values(smoke_run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg, res = smoke_run
    acc = EventAccumulator(str(res.run_dir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    base = "track/MPPI/horizontal_oval/rep0"
    for dof in ("pitch", "yaw"):
        for sig in ("reference", "state", "measured", "commanded"):
            assert f"{base}/{dof}/{sig}" in tags
    assert "metrics/MPPI/star/solve_ms" in tags and "metrics/MPPI/star/ess" in tags
    assert "figures/fig4" in acc.Tags()["images"]
    # Values read back equal what the simulation recorded.
    sim = res.sims["MPPI"]
    ev = acc.Scalars(f"{base}/pitch/state")
    assert [e.step for e in ev] == list(range(1, sim.state.shape[1] + 1))
    torch.testing.assert_close(
        torch.tensor([e.value for e in ev]), sim.state[0, :, 0].float(), rtol=1e-5, atol=1e-5
    )
    ref = acc.Scalars(f"{base}/yaw/reference")
    assert ref[0].value == pytest.approx(float(sim.target[0, 0, 1]), abs=1e-5)
    # Every episode of the batch, not only the first (one event per step holds them all).
    last = sim.state.shape[0] - 1
    name, rep = divmod(last, cfg.experiment.repeats)
    last_base = f"track/MPPI/{list(cfg.experiment.references)[name]}/rep{rep}"
    ev = acc.Scalars(f"{last_base}/yaw/state")
    assert [e.step for e in ev] == list(range(1, sim.state.shape[1] + 1))
    torch.testing.assert_close(torch.tensor([e.value for e in ev]),
                               sim.state[last, :, 1].float(), rtol=1e-5, atol=1e-5)
    solve = acc.Scalars("metrics/MPPI/star/solve_ms")
    torch.testing.assert_close(torch.tensor([e.value for e in solve]),
                               (sim.solve_time * 1e3).float(), rtol=1e-5, atol=1e-6)


def test_determinism_same_seed_same_csv_other_seed_differs(tmp_path):
    over = SHORT + ["experiment.timing_episodes=0"]
    cfg = load_config(ROOT / "configs" / "smoke.yaml", over)

    def table(c, name):
        rows = _rows(run_experiment(c, make_run_dir(tmp_path, name)).run_dir / "results.csv")
        return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]

    a, b = table(cfg, "a"), table(cfg, "b")
    assert a == b
    other = load_config(ROOT / "configs" / "smoke.yaml", over + ["experiment.seeds=[1]"])
    c = table(other, "c")
    assert [r["rmse_pitch"] for r in c] != [r["rmse_pitch"] for r in a]
    # Two evaluation seeds in one run: each seed's rows equal that seed's run alone.
    both = load_config(ROOT / "configs" / "smoke.yaml", over + ["experiment.seeds=[99, 1]"])
    d = table(both, "d")
    assert [r for r in d if r["seed"] == "99"] == a
    assert [r for r in d if r["seed"] == "1"] == c


def test_a_folder_with_a_finished_run_is_never_written_over(tmp_path):
    """Without ``resume`` a second run into the folder replaced its results.csv and config:
    the first run's finished results were lost without a word."""
    over = SHORT + ["experiment.timing_episodes=0", "experiment.references=[star]",
                    "experiment.repeats=1"]
    cfg = load_config(ROOT / "configs" / "smoke.yaml", over)
    run_dir = make_run_dir(tmp_path, "a")
    run_experiment(cfg, run_dir)
    before = (run_dir / "results.csv").read_text()
    other = load_config(ROOT / "configs" / "smoke.yaml", over + ["experiment.seeds=[7]"])
    with pytest.raises(ValueError, match="already holds a run"):
        run_experiment(other, run_dir)
    assert (run_dir / "results.csv").read_text() == before


@pytest.mark.parametrize("threads,batched", [(2, 2), (0, 3)])
def test_batched_runs_use_experiment_threads(tmp_path, monkeypatch, threads, batched):
    """Batched loops run on experiment.threads (0: the caller's count), timing loops on
    timing_threads, and the caller's count is restored. The thread calls are recorded, not
    made: switching threads inside the test process would slow the rest of the suite."""
    import i2ris_torch.experiment as experiment

    state = {"n": 3}
    monkeypatch.setattr(torch, "get_num_threads", lambda: state["n"])
    monkeypatch.setattr(torch, "set_num_threads", lambda n: state.update(n=n))
    seen: list[tuple[int, int]] = []
    real_loop = experiment._loop

    def loop(spec, cfg, setup, parts, reference, *args):
        seen.append((reference.shape[0], state["n"]))
        return real_loop(spec, cfg, setup, parts, reference, *args)

    monkeypatch.setattr(experiment, "_loop", loop)
    cfg = load_config(ROOT / "configs" / "smoke.yaml",
                      SHORT + [f"experiment.threads={threads}", "experiment.timing_threads=1"])
    run_experiment(cfg, make_run_dir(tmp_path, "threads"))
    assert state["n"] == 3
    batch = 2 * cfg.experiment.repeats
    assert {n for b, n in seen if b == batch} == {batched}
    assert {n for b, n in seen if b == 1} == {1}


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "eval" / "run.py"), *args],
        cwd=cwd, capture_output=True, text=True, timeout=300,
    )


def test_cli_bad_config_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("mppi:\n  num_sample: 3\n")
    out = _cli(str(bad), "--no-progress", cwd=tmp_path)
    assert out.returncode == 2
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "mppi.num_sample" in lines[0] and "bad.yaml" in lines[0]
    assert "Traceback" not in out.stderr


def test_cli_settings_the_data_cannot_fit_name_the_section_and_leave_no_folder(tmp_path):
    """More basis functions than bench transitions failed in the fitting code's own terms,
    after the run folder was made, and left it behind with only its config."""
    out = _cli(str(ROOT / "configs" / "smoke.yaml"), "--set", "rbf.num_basis=5000",
               "--root", str(tmp_path / "runs"), "--no-progress", "--compile-workers", "0",
               cwd=tmp_path)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: rbf: cannot fit the identifier")
    assert not list((tmp_path / "runs").glob("*/config.yaml"))


def test_cli_out_collision(tmp_path):
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "x").write_text("keep")
    out = _cli(str(ROOT / "configs" / "smoke.yaml"), "--out", str(tmp_path / "taken"),
               "--no-progress", cwd=tmp_path)
    assert out.returncode == 2 and "not empty" in out.stderr
    assert (tmp_path / "taken" / "x").read_text() == "keep"
