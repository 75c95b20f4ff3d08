"""Reliability (issue 7): bad config input through the entry point, runtime faults in the
closed loop, damaged asset files, SIGINT during a run, and resuming an interrupted run.

Extends tests/test_config.py (loader errors), tests/test_experiment.py (CLI exit 2, --out
collision, determinism), tests/test_kalman.py / tests/test_rbf.py (10^5-update float32 runs
keep P symmetric PSD) and tests/test_plant.py (damaged plant assets) without repeating them.
"""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import math
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from i2ris_torch.config import (
    ConfigError,
    CostConfig,
    KalmanConfig,
    MPPIConfig,
    dump_config,
    load_config,
)
from i2ris_torch.control.cost import QuadraticCost
from i2ris_torch.control.mppi import MPPI
from i2ris_torch.estimation.state import TipAngleEstimator
from i2ris_torch.experiment import run_experiment
from i2ris_torch.models.plant import ASSET_DIR, METADATA_FILE, PLANT_FILE, I2RISPlant
from i2ris_torch.models.rbf import RBFIdentifier, RBFModel
from i2ris_torch.results import (
    CSV_COLUMNS,
    TIMING_COLUMNS,
    check_resume,
    make_run_dir,
    read_results_csv,
    write_results_csv,
)
from i2ris_torch.sim import simulate
from i2ris_torch.trajectories import reference_trajectory
from i2ris_torch.types import PlantStep

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
RUN_PY = ROOT / "eval" / "run.py"
FAST = [
    "experiment.num_points=8",
    "experiment.timing_episodes=0",
    "mppi.compile=false",
    "experiment.tensorboard=false",
    "experiment.figures=false",
]


def _load_entry_point():
    spec = importlib.util.spec_from_file_location("i2ris_eval_run", RUN_PY)
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(module)
    return module


ENTRY = _load_entry_point()


def _main(argv: list[str], capsys) -> tuple[int, list[str]]:
    """Run ``eval/run.py`` in this process; return (exit code, non-empty stderr lines)."""
    try:
        rc = ENTRY.main(argv)
    except SystemExit as err:  # argparse
        rc = err.code
    err_text = capsys.readouterr().err
    return rc, [ln for ln in err_text.splitlines() if ln.strip()]


def _csv_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


# ------------------------------------------------------------------------------------------
# Configs: one line naming file and key, exit 2, no traceback (--debug shows it)
# ------------------------------------------------------------------------------------------

BAD_CONFIGS = [
    # (id, YAML text, text the single stderr line must contain besides the file name)
    ("misspelt-key", "mppi:\n  num_sampels: 3\n",
     ["mppi.num_sampels", "did you mean 'mppi.num_samples'"]),
    ("unknown-section", "mpi:\n  horizon: 3\n", ["mpi", "did you mean 'mppi'"]),
    ("wrong-type-int", "mppi:\n  num_samples: many\n", ["mppi.num_samples", "integer"]),
    ("wrong-type-list", "experiment:\n  references: 3\n", ["experiment.references", "list"]),
    ("wrong-type-bool", "mppi:\n  compile: maybe\n", ["mppi.compile", "true/false"]),
    ("section-not-mapping", "mppi: 3\n", ["mppi", "mapping"]),
    ("M<=0", "mppi:\n  num_samples: 0\n", ["mppi.num_samples", ">= 1"]),
    ("H<=0", "mppi:\n  horizon: -1\n", ["mppi.horizon", ">= 1"]),
    ("mpc-H<=0", "mpc:\n  horizon: 0\n", ["mpc.horizon", ">= 1"]),
    ("lambda<=0", "mppi:\n  temperature: 0\n", ["mppi.temperature", "> 0"]),
    ("sigma<=0", "mppi:\n  noise_std: -0.1\n", ["mppi.noise_std", "> 0"]),
    ("K<1", "gmr:\n  num_components: 0\n", ["gmr.num_components", ">= 1"]),
    ("N<1", "rbf:\n  num_basis: 0\n", ["rbf.num_basis", ">= 1"]),
    ("negative-measurement-noise", "noise:\n  camera_var: -1\n",
     ["noise.camera_var", ">= 0"]),
    ("negative-process-noise", "kalman:\n  process_noise: -1e-4\n",
     ["kalman.process_noise", ">= 0"]),
    ("negative-camera-noise", "bench:\n  camera_noise_std_deg: -0.5\n",
     ["bench.camera_noise_std_deg", ">= 0"]),
    ("nan", "mppi:\n  temperature: .nan\n", ["mppi.temperature", "finite"]),
    ("nan-word", "mppi:\n  noise_std: nan\n", ["mppi.noise_std", "finite"]),
    ("inf", "noise:\n  process_coeff: .inf\n", ["noise.process_coeff", "finite"]),
    ("minus-inf", "cost:\n  state_weight: -.inf\n", ["cost.state_weight", "finite"]),
    ("empty-file", "", ["empty"]),
    ("only-comments", "# nothing here\n", ["empty"]),
    ("yaml-syntax", "mppi:\n  horizon: [1, 2\n", ["YAML syntax error", "line"]),
    ("yaml-tab", "mppi:\n\thorizon: 3\n", ["YAML syntax error", "line 2"]),
    ("duplicate-key", "mppi:\n  horizon: 3\n  horizon: 4\n", ["horizon", "duplicate", "line 3"]),
    ("duplicate-section", "mppi: {horizon: 3}\nmppi: {horizon: 4}\n", ["mppi", "duplicate"]),
    ("controller-override", "experiment:\n  controllers:\n"
     "    - {name: a, type: mppi, overrides: {num_samples: 0}}\n",
     ["experiment.controllers[0].overrides.num_samples", ">= 1"]),
    ("duplicate-controller-name", "experiment:\n  controllers:\n"
     "    - {name: a, type: mppi}\n    - {name: a, type: mpc}\n",
     ["experiment.controllers[1].name", "duplicate controller name"]),
    ("unknown-reference", "experiment:\n  references: [circle]\n",
     ["experiment.references", "unknown reference 'circle'"]),
]


@pytest.mark.parametrize("text,expected", [c[1:] for c in BAD_CONFIGS],
                         ids=[c[0] for c in BAD_CONFIGS])
def test_cli_bad_config_one_line_naming_file_and_key(tmp_path, capsys, text, expected):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    root = tmp_path / "runs"
    rc, lines = _main([str(path), "--no-progress", "--root", str(root)], capsys)
    assert rc == 2
    assert len(lines) == 1, lines
    assert lines[0].startswith("error: ") and str(path) in lines[0]
    for part in expected:
        assert part in lines[0], (part, lines[0])
    assert not root.exists()  # rejected before any run folder is made


def test_cli_non_utf8_and_missing_file(tmp_path, capsys):
    bad = tmp_path / "latin.yaml"
    bad.write_bytes(b"name: \xff\xfe\n")
    rc, lines = _main([str(bad), "--no-progress"], capsys)
    assert rc == 2 and len(lines) == 1 and str(bad) in lines[0] and "cannot read" in lines[0]
    missing = tmp_path / "nope.yaml"
    rc, lines = _main([str(missing), "--no-progress"], capsys)
    assert rc == 2 and lines == [f"error: {missing}: file not found"]


def test_cli_bad_override_names_the_key(tmp_path, capsys):
    rc, lines = _main([str(SMOKE), "--set", "mppi.temperature=-1", "--no-progress",
                       "--root", str(tmp_path)], capsys)
    assert rc == 2 and len(lines) == 1
    assert str(SMOKE) in lines[0] and "mppi.temperature" in lines[0]
    rc, lines = _main([str(SMOKE), "--set", "mppi.temperature", "--no-progress"], capsys)
    assert rc == 2 and len(lines) == 1 and "key=value" in lines[0]


@pytest.mark.parametrize("device,expected", [
    ("banana", "torch knows no device 'banana'"),
    ("cuda", "'cuda' is not available on this machine"),
])
def test_cli_device_this_machine_lacks_one_line_no_folder(tmp_path, capsys, device, expected):
    if device == "cuda" and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    rc, lines = _main([str(SMOKE), "--set", f"experiment.device={device}", "--no-progress",
                       "--root", str(tmp_path / "runs")], capsys)
    assert rc == 2 and len(lines) == 1, lines
    assert "experiment.device" in lines[0] and expected in lines[0] and str(SMOKE) in lines[0]
    assert not (tmp_path / "runs").exists()  # checked before the run folder is made


def test_cli_unexpected_failure_is_one_line_and_keeps_results(tmp_path, capsys, monkeypatch):
    """An error the run cannot foresee (here: out of memory in the first batch) ends in one
    line naming the run folder, not a traceback."""
    from i2ris_torch import experiment

    def out_of_memory(*args, **kwargs):
        raise RuntimeError("DefaultCPUAllocator: can't allocate memory: you tried to allocate "
                           "160000000000 bytes.\nsecond line")

    monkeypatch.setattr(experiment, "run_experiment", out_of_memory)
    out = tmp_path / "run"
    rc, lines = _main([str(SMOKE), "--no-progress", "--compile-workers", "0", "--out",
                       str(out)], capsys)
    assert rc == 1 and len(lines) == 1, lines
    assert lines[0].startswith("error: RuntimeError: DefaultCPUAllocator") and str(out) in lines[0]


def test_cli_debug_shows_the_traceback_in_process(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text("mppi:\n  num_samples: 0\n")
    rc, lines = _main([str(path), "--debug", "--no-progress"], capsys)
    assert rc == 2
    assert lines[0].startswith("Traceback") and "ConfigError" in "\n".join(lines)
    assert lines[-1].startswith("error: ") and "mppi.num_samples" in lines[-1]


def test_cli_debug_traceback_subprocess(tmp_path):
    """A real process: without --debug one line (tests/test_experiment.py), with it the
    traceback, same exit code."""
    path = tmp_path / "bad.yaml"
    path.write_text("mppi:\n  horizon: 0\n")
    out = subprocess.run([sys.executable, str(RUN_PY), str(path), "--debug", "--no-progress"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "Traceback (most recent call last)" in out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith(f"error: {path}: mppi.horizon")


def test_cli_needs_a_config_or_resume(capsys):
    rc, lines = _main(["--no-progress"], capsys)
    assert rc == 2 and "config" in lines[-1]
    rc, lines = _main([str(SMOKE), "--out", "a", "--resume", "b"], capsys)
    assert rc == 2 and "not allowed with" in lines[-1]


# ------------------------------------------------------------------------------------------
# Runtime faults
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dropout_run(tmp_path_factory):
    """The smoke config (B = 4 episodes, MPPI + MPC) with 25 % sensor dropout."""
    cfg = load_config(SMOKE, FAST + ["experiment.dropout_rate=0.25"])
    res = run_experiment(cfg, make_run_dir(tmp_path_factory.mktemp("runs"), cfg.name))
    return cfg, res


def test_dropout_counts_in_results_csv(dropout_run):
    cfg, res = dropout_run
    rows = _csv_rows(res.run_dir / "results.csv")
    assert [r["controller"] for r in rows] == ["MPPI"] * 4 + ["MPC"] * 4
    per_dof_steps = 2 * (cfg.experiment.num_points - 1)  # D x S measurements per episode
    dropped = [int(r["dropped"]) for r in rows]
    # Binomial(56, 0.25) per controller: mean 14, sd 3.2.
    assert 4 <= sum(dropped[:4]) <= 26, dropped
    assert all(0 <= d <= per_dof_steps for d in dropped)
    # Common random numbers: both controllers lose the same measurements.
    assert dropped[:4] == dropped[4:]
    for r in rows:
        # A dropped sample leaves no transition to learn from: the identifier skips the update
        # into it and (its start being missing) the one after it.
        assert int(r["dropped"]) <= int(r["skipped_updates"]) <= 2 * int(r["dropped"]) + 2
        for key in ("rmse_pitch", "rmse_yaw", "rmse_meas_pitch", "ratio_pitch", "ratio_yaw"):
            assert math.isfinite(float(r[key])), (key, r)
    for name, sim in res.sims.items():
        assert torch.isfinite(sim.control).all(), name
        assert sim.control.abs().max() <= cfg.limits.max_increment + 1e-6
        assert torch.equal(sim.dropped, torch.isnan(sim.measurement).sum(1)), name
    md = (res.run_dir / "results.md").read_text()
    assert "skipped identifier updates" in md
    total = sum(dropped[:4])
    assert any(line.startswith("| MPPI |") and f"| {total} |" in line for line in md.splitlines())


class FaultyPlant:
    """The shipped plant, with NaN / +inf / -inf measurements at given (step, episode, DoF):
    a plain wrapper that edits the :class:`PlantStep` it passes on."""

    def __init__(self, faults: dict[tuple[int, int, int], float]) -> None:
        self.plant = I2RISPlant.pretrained(dtype=torch.float64)
        self.faults = faults
        self.k = 0

    def reset(self, batch_size, theta0=None, generator=None) -> PlantStep:
        self.k = 0
        return self.plant.reset(batch_size=batch_size, theta0=theta0, generator=generator)

    def step(self, u) -> PlantStep:
        s = self.plant.step(u.double())
        z = s.measurement.clone()
        for (k, b, d), value in self.faults.items():
            if k == self.k:
                z[b, d] = value
        self.k += 1
        return dataclasses.replace(s, measurement=z)


FAULTS = {(1, 0, 0): float("nan"), (2, 0, 0): float("inf"), (2, 1, 1): -float("inf"),
          (5, 1, 0): float("nan"), (6, 1, 0): float("inf"), (7, 0, 1): float("nan")}


@pytest.mark.parametrize("feedback", ["measurement", "estimate"])
def test_nan_inf_measurements_skip_updates_and_commands_stay_valid(feedback):
    T, B = 12, 2
    ref = torch.from_numpy(reference_trajectory("horizontal_oval", T)).float()
    ref = ref.unsqueeze(0).expand(B, -1, -1).contiguous()
    ident = RBFIdentifier.pretrained(dtype=torch.float32)
    cfg = MPPIConfig(num_samples=32, horizon=8, sampling="gaussian", noise_std=0.02,
                     adaptive_temperature=True, compile=False)
    ctrl = MPPI(ident, cfg, QuadraticCost())
    est = TipAngleEstimator(ident) if feedback == "estimate" else None
    plant = FaultyPlant(FAULTS)
    g = torch.Generator().manual_seed(3)
    sim = simulate(plant, ctrl, ref, identifier=ident, estimator=est, feedback=feedback,
                   plant_generator=g, control_generator=torch.Generator().manual_seed(4))
    expected = torch.zeros(B, 2, dtype=torch.long)
    for _, b, d in FAULTS:
        expected[b, d] += 1
    assert torch.equal(sim.dropped, expected)
    # Each bad sample removes the transition into it and the one out of it (two in a row
    # share one), and never more.
    assert (sim.skipped_updates >= expected).all()
    assert (sim.skipped_updates <= 2 * expected).all()
    assert torch.isfinite(sim.control).all() and torch.isfinite(sim.feedback).all()
    assert sim.control.abs().max() <= ctrl.limits.max_increment + 1e-6
    assert torch.isfinite(ident.weights).all() and torch.isfinite(ident.covariance).all()
    assert torch.isfinite(sim.rmse).all() and torch.isfinite(sim.rmse_measured).all()
    assert torch.equal(torch.isnan(sim.measurement).sum(1), expected)  # inf recorded as NaN
    if est is not None:
        assert torch.isfinite(est.x).all()
    else:
        # Raw feedback holds the last valid measurement over a gap.
        torch.testing.assert_close(sim.feedback[0, 2, 0], sim.measurement[0, 0, 0])
        torch.testing.assert_close(sim.feedback[0, 3, 0], sim.measurement[0, 0, 0])


@pytest.mark.parametrize("preset", ["paper", "default"])
@pytest.mark.parametrize("u_eps", [0.0, 1e-6])
def test_ratio_form_exact_zero_increments_never_nan(preset, u_eps, dtype):
    """Paper's ratio z = (x_next - x)/u: u = 0 exactly (0/0) skips, dx = 0 exactly updates."""
    kal = KalmanConfig(preset=preset, measurement="ratio", u_eps=u_eps)
    m = RBFIdentifier.pretrained(kalman=kal, dtype=dtype)
    m.reset(3)
    x = torch.tensor([[1.0, 2.0], [3.0, -4.0], [0.0, 0.0]], dtype=dtype)
    u = torch.tensor([[0.0, 0.0], [0.01, 0.0], [0.0, -0.02]], dtype=dtype)
    w0 = m.weights.clone()
    for _ in range(50):
        step = m.update(x, u, x.clone())  # exact-zero increments everywhere
        assert torch.equal(step.skipped, u == 0)
        for t in (step.innovation, step.innovation_variance, step.gain_norm,
                  step.prediction_error):
            assert torch.isfinite(t).all()
    assert torch.isfinite(m.weights).all() and torch.isfinite(m.covariance).all()
    assert torch.equal(m.weights[u == 0], w0[u == 0])
    assert not torch.equal(m.weights[u != 0], w0[u != 0])  # dx = 0 is information
    P = m.covariance
    assert torch.equal(P, P.transpose(-1, -2))
    assert (torch.linalg.eigvalsh(P.double())[..., 0] > 0).all()


@pytest.mark.parametrize("temperature", [1e-6, 1e3])
@pytest.mark.parametrize("adaptive", [False, True])
def test_mppi_extreme_temperature_and_huge_costs_stay_finite(temperature, adaptive, dtype):
    """Cost weights 1e6..1e8 with the state 60 deg from the target: J ~ 1e12."""
    B, M, Hh = 3, 64, 8
    ident = RBFIdentifier.pretrained(dtype=dtype)
    ident.reset(B)
    cost = QuadraticCost.from_config(
        CostConfig(state_weight=1e6, control_weight=1e6, terminal_weight=1e8))
    cfg = MPPIConfig(num_samples=M, horizon=Hh, temperature=temperature, noise_std=0.05,
                     sampling="gaussian", adaptive_temperature=adaptive, compile=False)
    ctrl = MPPI(ident, cfg, cost)
    ctrl.reset(B)
    x = torch.tensor([[30.0, -30.0], [0.0, 0.0], [45.0, 45.0]], dtype=dtype)
    target = torch.tensor([[-30.0, 30.0], [1e-3, 0.0], [-45.0, -45.0]], dtype=dtype)
    theta = torch.zeros(B, 2, dtype=dtype)
    g = torch.Generator().manual_seed(0)
    for _ in range(4):
        r = ctrl(x, target, generator=g, theta=theta)
        for t in (r.u, r.U, r.cost, r.weights, r.ess):
            assert torch.isfinite(t).all()
        assert r.u.abs().max() <= ctrl.limits.max_increment + 1e-6
        assert (r.weights >= 0).all()
        torch.testing.assert_close(r.weights.sum(1), torch.ones(B, 2, dtype=dtype),
                                   rtol=0, atol=1e-5)
        assert ((r.ess >= 1 - 1e-4) & (r.ess <= M + 1e-3)).all()
        x = ident(x, r.u)
        theta = theta + r.u
    assert r.sample_costs.amax() > 1e9  # the costs really were huge


# ------------------------------------------------------------------------------------------
# Files: damaged assets (temp copies only; the shipped assets are read, never written)
# ------------------------------------------------------------------------------------------


@pytest.fixture
def ident_copy(tmp_path):
    src = ASSET_DIR / "identifier.pt"
    dst = tmp_path / "identifier.pt"
    shutil.copy(src, dst)
    return dst


def test_identifier_asset_truncated_or_wrong_kind_names_the_file(ident_copy, tmp_path):
    assert RBFModel.load(ident_copy).num_basis == 10
    data = ident_copy.read_bytes()
    ident_copy.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"identifier\.pt: cannot read identifier asset"):
        RBFModel.load(ident_copy)
    ident_copy.write_bytes(b"")
    with pytest.raises(ValueError, match=r"identifier\.pt: cannot read identifier asset"):
        RBFModel.load(ident_copy)
    torch.save([1, 2, 3], ident_copy)
    with pytest.raises(ValueError, match=r"identifier\.pt: cannot read identifier asset"):
        RBFModel.load(ident_copy)
    state = torch.load(ASSET_DIR / "identifier.pt", weights_only=True)
    del state["widths"]
    torch.save(state, ident_copy)
    with pytest.raises(ValueError, match=r"identifier\.pt: identifier asset lacks \['widths'\]"):
        RBFModel.load(ident_copy)


@pytest.mark.parametrize("key,bad", [
    ("centers", lambda t: t[..., :1]),  # broadcasts into (D, N, 2) without an error
    ("widths", lambda t: t[:, :5]),
])
def test_identifier_asset_mismatched_shapes_name_the_file(ident_copy, key, bad):
    state = torch.load(ASSET_DIR / "identifier.pt", weights_only=True)
    state[key] = bad(state[key])
    torch.save(state, ident_copy)
    with pytest.raises(ValueError, match=r"identifier\.pt"):
        RBFModel.load(ident_copy)


def test_identifier_asset_non_finite_names_the_file(ident_copy):
    state = torch.load(ASSET_DIR / "identifier.pt", weights_only=True)
    state["prior_weights"][0, 0] = float("nan")
    torch.save(state, ident_copy)
    with pytest.raises(ValueError, match=r"identifier\.pt"):
        RBFModel.load(ident_copy)


def test_plant_asset_mismatched_metadata_and_empty_file(tmp_path):
    """Beyond tests/test_plant.py: an empty plant.pt, and metadata of another plant."""
    d = tmp_path / "p"
    d.mkdir()
    shutil.copy(ASSET_DIR / PLANT_FILE, d / PLANT_FILE)
    (d / PLANT_FILE).write_bytes(b"")
    with pytest.raises(ValueError, match=r"plant\.pt: cannot read plant asset"):
        I2RISPlant.from_directory(d)
    other = I2RISPlant.pretrained(dtype=torch.float64)
    other.gmrs[0].means.add_(0.01)  # a different fit with its own consistent metadata
    other.save(tmp_path / "o")
    shutil.copy(ASSET_DIR / PLANT_FILE, d / PLANT_FILE)
    shutil.copy(tmp_path / "o" / METADATA_FILE, d / METADATA_FILE)
    with pytest.raises(ValueError, match=r"plant\.pt: sha256 does not match plant\.json"):
        I2RISPlant.from_directory(d)


def test_plant_asset_non_finite_data_mean_names_the_file(tmp_path):
    state = I2RISPlant.pretrained().plant_state()
    state["gmrs"][0]["data_mean"][0] = float("nan")
    (tmp_path / "p").mkdir()
    torch.save(state, tmp_path / "p" / PLANT_FILE)
    with pytest.raises(ValueError, match=r"plant\.pt"):
        I2RISPlant.from_directory(tmp_path / "p")


def test_damaged_results_csv_names_the_file(tmp_path):
    path = tmp_path / "results.csv"
    path.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match=r"results\.csv: columns"):
        read_results_csv(path)
    header = ",".join(CSV_COLUMNS)
    path.write_text(header + "\nMPPI,star,0\n")  # truncated row
    with pytest.raises(ValueError, match=r"results\.csv: line 2 is truncated"):
        read_results_csv(path)
    path.write_text(header + "\n" + ",".join(["MPPI", "star"] + ["x"] * (len(CSV_COLUMNS) - 2)))
    with pytest.raises(ValueError, match=r"results\.csv: bad value"):
        read_results_csv(path)


# ------------------------------------------------------------------------------------------
# SIGINT during a run, results.csv growing per batch
# ------------------------------------------------------------------------------------------


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def test_sigint_keeps_finished_episodes_and_exits_130(tmp_path):
    """Started with SIGINT ignored (as from a shell job): the run installs its own handler.
    SIGINT arrives once the first controller's batch is in results.csv, while a slow second
    controller (M = 5000) runs."""
    run_dir = tmp_path / "run"
    controllers = ("[{name: MPPI, type: mppi, feedback: estimate, target: preview}, "
                   "{name: MPPI-big, type: mppi, overrides: {num_samples: 5000}}]")
    cmd = [sys.executable, str(RUN_PY), str(SMOKE), "--no-progress", "--out", str(run_dir),
           "--batch-processes", "1",  # one after another (workers: test_batch_processes.py)
           "--set", "experiment.num_points=10", "--set", "experiment.timing_episodes=0",
           "--set", "experiment.tensorboard=false", "--set", "experiment.figures=false",
           "--set", f"experiment.controllers={controllers}"]
    with (tmp_path / "stderr").open("w") as err:
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=err,
                                preexec_fn=_ignore_sigint)
        csv_path = run_dir / "results.csv"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if csv_path.is_file() and len(_csv_rows(csv_path)) > 0:
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the run ended before it could be interrupted"
        assert csv_path.is_file(), "no results.csv within 120 s"
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=60)
    stderr = (tmp_path / "stderr").read_text()
    assert rc == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr
    rows = _csv_rows(csv_path)
    assert [(r["controller"], r["reference"], r["repeat"]) for r in rows] == [
        ("MPPI", ref, str(rep)) for ref in ("horizontal_oval", "star") for rep in (0, 1)
    ]
    for r in rows:
        assert set(r) == set(CSV_COLUMNS)
        for key in ("rmse_pitch", "rmse_yaw", "ratio_pitch", "ratio_yaw", "ess_mean"):
            assert math.isfinite(float(r[key])), (key, r)
    md = (run_dir / "results.md").read_text()
    assert "**Interrupted**" in md and "| horizontal_oval | MPPI |" in md
    assert "MPPI-big" not in md
    assert not list(run_dir.glob("*.tmp"))


def test_results_csv_written_after_each_batch_before_timing(tmp_path):
    """Rows of a finished batch reach results.csv before the next controller starts; the
    (long) timing runs come last and fill in ms_per_step of rows already written."""
    run_dir = make_run_dir(tmp_path, "t")
    seen: list[int] = []

    def rows_now(_steps: int) -> None:
        p = run_dir / "results.csv"
        seen.append(len(_csv_rows(p)) if p.is_file() else 0)

    cfg = load_config(SMOKE, FAST + ["experiment.references=[star]", "experiment.repeats=1",
                                     "experiment.timing_episodes=1"])
    run_experiment(cfg, run_dir, progress=rows_now)
    steps = cfg.experiment.num_points - 1
    # One progress call per control step of each batch: the MPPI batch sees no rows yet,
    # the MPC batch sees the MPPI row written.
    assert seen == [0] * steps + [1] * steps
    rows = _csv_rows(run_dir / "results.csv")
    assert [r["controller"] for r in rows] == ["MPPI", "MPC"]
    assert all(math.isfinite(float(r["ms_per_step"])) for r in rows)


# ------------------------------------------------------------------------------------------
# Resume / restart
# ------------------------------------------------------------------------------------------


def _without_timing(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def test_resume_runs_only_unfinished_controllers_and_matches_a_full_run(dropout_run, tmp_path):
    cfg, full = dropout_run
    resumed = tmp_path / "resumed"
    shutil.copytree(full.run_dir, resumed)
    lines = (resumed / "results.csv").read_text().splitlines()
    # As left by an interruption during MPC (+ one stray MPC row, as from an older writer).
    (resumed / "results.csv").write_text("\n".join(lines[:6]) + "\n")
    (resumed / "results.md").write_text("# Results: smoke\n\n**Interrupted**\n")
    res = run_experiment(cfg, resumed, resume=True)
    assert list(res.sims) == ["MPC"]  # MPPI kept from results.csv, not rerun
    a = _without_timing(_csv_rows(full.run_dir / "results.csv"))
    b = _without_timing(_csv_rows(resumed / "results.csv"))
    assert a == b  # each controller's random streams depend only on the seed
    assert "Interrupted" not in (resumed / "results.md").read_text()
    assert (resumed / "config.yaml").read_text() == (full.run_dir / "config.yaml").read_text()


def test_an_interrupted_resume_keeps_the_rows_it_had_not_run_again(tmp_path, monkeypatch):
    """A run stopped during its timing runs has every episode but no ms_per_step, so a resume
    runs its first seed's batches again; stopped again after the first of them, it wrote
    results.csv without the other batch's earlier rows: finished episodes were lost."""
    from i2ris_torch import experiment
    from i2ris_torch.experiment import RunInterrupted

    cfg = load_config(SMOKE, FAST + ["experiment.timing_episodes=1"])
    run_dir = make_run_dir(tmp_path, "t")
    run_experiment(cfg, run_dir)
    path = run_dir / "results.csv"
    rows = _csv_rows(path)
    with path.open("w", newline="") as fh:  # as left by a Ctrl-C during the timing runs
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows([{**r, "ms_per_step": "nan"} for r in rows])
    real = experiment.BatchRunner.run
    calls = []

    def stop_at_the_second(self, *args, **kwargs):  # noqa: ANN001, ANN202
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, *args, **kwargs)

    monkeypatch.setattr(experiment.BatchRunner, "run", stop_at_the_second)
    with pytest.raises(RunInterrupted):
        run_experiment(cfg, run_dir, resume=True)
    after = _csv_rows(path)
    assert [r["controller"] for r in after] == [r["controller"] for r in rows]
    assert _without_timing(after) == _without_timing(rows)


def test_resume_refuses_one_episode_twice_with_other_values(dropout_run, tmp_path):
    """The later of two rows of one episode won silently and went into the table."""
    cfg, full = dropout_run
    run_dir = tmp_path / "dup"
    shutil.copytree(full.run_dir, run_dir)
    lines = (run_dir / "results.csv").read_text().splitlines()
    cells = lines[1].split(",")
    cells[4] = "99"  # rmse_pitch of the first episode, again, with another value
    (run_dir / "results.csv").write_text("\n".join([*lines, ",".join(cells)]) + "\n")
    with pytest.raises(ValueError, match=r"results.csv: line 10 repeats the episode of line 2"):
        run_experiment(cfg, run_dir, resume=True)


@pytest.mark.parametrize(("column", "value"), [(0, "MPPI-other"), (1, "star_2"), (2, "7"),
                                               (3, "12345")])
def test_resume_refuses_an_episode_the_config_does_not_run(dropout_run, tmp_path, column,
                                                            value):
    """A row of another controller, reference, repeat or seed was dropped from the rewritten
    results.csv without a word: a finished result lost."""
    cfg, full = dropout_run
    run_dir = tmp_path / "foreign"
    shutil.copytree(full.run_dir, run_dir)
    lines = (run_dir / "results.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[:4] == ["controller", "reference", "repeat", "seed"]
    cells = lines[1].split(",")
    cells[column] = value
    (run_dir / "results.csv").write_text("\n".join([*lines, ",".join(cells)]) + "\n")
    before = (run_dir / "results.csv").read_bytes()
    with pytest.raises(ValueError, match=r"line 10 holds an episode that the config does not"):
        run_experiment(cfg, run_dir, resume=True)
    assert (run_dir / "results.csv").read_bytes() == before


def test_resume_of_a_run_with_a_csv_reference(tmp_path):
    """Its rows name the reference by the file's stem, the config by its path: every resume
    of such a run was refused as holding episodes the config does not run."""
    csv_path = tmp_path / "line.csv"
    csv_path.write_text("pitch,yaw\n" + "".join(f"{i},{i / 2}\n" for i in range(8)))
    cfg = load_config(SMOKE, FAST + [f"experiment.references=[star, {csv_path}]",
                                     "experiment.seeds=[0, 1]"])
    res = run_experiment(cfg, make_run_dir(tmp_path / "runs", cfg.name))
    rows = _csv_rows(res.run_dir / "results.csv")
    assert {r["reference"] for r in rows} == {"star", "line"}
    # Interrupted after seed 0: the resume runs seed 1 only and keeps seed 0's rows.
    kept = [r for r in read_results_csv(res.run_dir / "results.csv") if r["seed"] == 0]
    write_results_csv(res.run_dir / "results.csv", kept)
    again = run_experiment(cfg, res.run_dir, resume=True)
    assert _without_timing(_csv_rows(again.run_dir / "results.csv")) == _without_timing(rows)


def test_resume_of_a_finished_run_reruns_nothing(dropout_run, tmp_path, capsys):
    cfg, full = dropout_run
    done = tmp_path / "done"
    shutil.copytree(full.run_dir, done)
    before = (done / "results.csv").read_bytes()
    # Through the entry point, config taken from the folder, overrides none.
    rc, _ = _main(["--resume", str(done), "--no-progress"], capsys)
    assert rc == 0
    assert (done / "results.csv").read_bytes() == before  # timing columns too: nothing reran


def test_resume_rejects_another_config(dropout_run, tmp_path, capsys):
    cfg, full = dropout_run
    other = tmp_path / "other"
    shutil.copytree(full.run_dir, other)
    rc, lines = _main([str(SMOKE), *sum((["--set", o] for o in FAST), []),
                       "--set", "experiment.dropout_rate=0.3", "--resume", str(other),
                       "--no-progress"], capsys)
    assert rc == 2 and len(lines) == 1
    assert str(other / "config.yaml") in lines[0] and "experiment.dropout_rate" in lines[0]
    assert "differs" in lines[0]
    with pytest.raises(ConfigError, match="experiment.dropout_rate"):
        check_resume(load_config(SMOKE, FAST), other)
    empty = tmp_path / "empty"
    empty.mkdir()
    rc, lines = _main([str(SMOKE), "--resume", str(empty), "--no-progress"], capsys)
    assert rc == 2 and len(lines) == 1 and "config.yaml" in lines[0] and "cannot resume" in lines[0]
    rc, lines = _main([str(SMOKE), "--resume", str(tmp_path / "nowhere"), "--no-progress"],
                      capsys)
    assert rc == 2 and len(lines) == 1 and "not a run folder" in lines[0]


def test_restart_is_a_new_folder(dropout_run, tmp_path):
    cfg, _ = dropout_run
    a = make_run_dir(tmp_path, cfg.name)
    (a / "config.yaml").write_text(dump_config(cfg))
    b = make_run_dir(tmp_path, cfg.name)
    assert a != b and b.is_dir() and not any(b.iterdir())


def test_a_resumed_run_draws_fig4_from_the_kept_tip_paths(tmp_path):
    """Before, a run finished by --resume had no fig4.png (and no figures/fig4 image): the
    figure needed every controller's closed loop from the same call."""
    import matplotlib.image as mpimg

    from i2ris_torch.experiment import TIP_PATHS_FILE, load_tip_paths

    figures = [o for o in FAST if not o.startswith("experiment.figures")] + [
        "experiment.figures=true", "experiment.references=[star]", "experiment.repeats=1"]
    cfg = load_config(SMOKE, figures)
    full = run_experiment(cfg, make_run_dir(tmp_path, "full"))
    assert set(load_tip_paths(full.run_dir)) == {"MPPI", "MPC"}
    resumed = tmp_path / "resumed"
    shutil.copytree(full.run_dir, resumed)
    lines = (resumed / "results.csv").read_text().splitlines()
    (resumed / "results.csv").write_text("\n".join(lines[:2]) + "\n")  # MPPI's row only
    (resumed / "fig4.png").unlink()
    res = run_experiment(cfg, resumed, resume=True)
    assert list(res.sims) == ["MPC"] and res.notes == []
    assert (mpimg.imread(resumed / "fig4.png") == mpimg.imread(full.run_dir / "fig4.png")).all()
    # A folder without the kept paths (written before they were kept): no figure, a note.
    (resumed / TIP_PATHS_FILE).unlink()
    (resumed / "results.csv").write_text("\n".join(lines[:2]) + "\n")
    (resumed / "fig4.png").unlink()
    res = run_experiment(cfg, resumed, resume=True)
    assert not (resumed / "fig4.png").exists()
    assert len(res.notes) == 1 and "fig4.png not drawn" in res.notes[0] and "MPPI" in res.notes[0]


def test_run_experiment_names_a_run_dir_that_is_not_a_folder(tmp_path):
    cfg = load_config(SMOKE, FAST)
    with pytest.raises(ValueError, match="is not a folder; make one with .*make_run_dir"):
        run_experiment(cfg, tmp_path / "missing")


def test_tip_paths_keep_any_controller_name(tmp_path):
    """Names were numpy.savez keywords: 'file' raised a TypeError mid-run and 'allow_pickle'
    was dropped."""
    from i2ris_torch.experiment import load_tip_paths, save_tip_paths

    paths = {name: np.full((2, 3, 2), float(i)) for i, name in
             enumerate(["MPPI", "file", "allow_pickle", "arr_0"])}
    save_tip_paths(tmp_path, paths)
    loaded = load_tip_paths(tmp_path)
    assert list(loaded) == list(paths)
    assert all(np.array_equal(loaded[k], v) for k, v in paths.items())
    assert [p.name for p in tmp_path.iterdir()] == ["fig4_paths.npz"]
