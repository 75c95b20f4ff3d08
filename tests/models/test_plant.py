"""I2RISPlant: disturbance forms, noise law, limits, assets (docs/method.md §2).

``reset``/``step`` return a :class:`~i2ris_torch.types.PlantStep`; the noise law comes from
:class:`~i2ris_torch.config.NoiseConfig` and the motor range from
:class:`~i2ris_torch.config.ControlLimits` (docs/method.md §1, §2.3).
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from i2ris_torch import I2RISPlant, PlantConfig
from i2ris_torch.config import ControlLimits, NoiseConfig
from i2ris_torch.data import DEFAULT_BENCH_CSV
from i2ris_torch.models.plant import ASSET_DIR, METADATA_FILE, PLANT_FILE
from i2ris_torch.types import PlantStep

QUIET = NoiseConfig(process_coeff=0.0, camera_var=0.0)  # no process and no camera noise


@pytest.fixture(scope="module")
def plant64() -> I2RISPlant:
    return I2RISPlant.pretrained(dtype=torch.float64)


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def run(plant: I2RISPlant, seed: int, steps: int = 20, batch: int = 4) -> torch.Tensor:
    u = 0.05 * torch.randn(steps, batch, 2, generator=gen(99), dtype=torch.float64)
    zs = [plant.reset(batch, generator=gen(seed)).measurement]
    zs += [plant.step(u[k].to(plant.theta.dtype)).measurement for k in range(steps)]
    return torch.stack(zs)


def test_shipped_assets_match_shipped_data() -> None:
    meta = json.loads((ASSET_DIR / METADATA_FILE).read_text())
    digest = hashlib.sha256(DEFAULT_BENCH_CSV.read_bytes()).hexdigest()
    assert meta["bench_data_sha256"] == digest, "rerun train/fit_plant.py after the data changed"
    assert meta["num_components"] == 15


def test_pretrained_mean_is_monotone_and_calibrated(plant64: I2RISPlant) -> None:
    assert (plant64.monotonicity() > 1.0).all()
    slope = plant64.slope(torch.zeros(1, 2, dtype=torch.float64))
    assert ((slope > 17.0) & (slope < 24.0)).all(), slope
    ends = plant64.mean(torch.tensor([[-3.0, -3.0], [3.0, 3.0]], dtype=torch.float64))
    assert (ends[0] < -38).all() and (ends[1] > 38).all(), ends


def test_slope_matches_finite_difference(plant64: I2RISPlant) -> None:
    theta = torch.tensor([[-2.0, 1.0], [0.3, -0.4]], dtype=torch.float64)
    h = 1e-6
    fd = (plant64.mean(theta + h) - plant64.mean(theta - h)) / (2 * h)
    torch.testing.assert_close(plant64.slope(theta), fd, rtol=1e-6, atol=1e-6)


def test_seeded_runs_identical_and_seeds_differ(plant64: I2RISPlant) -> None:
    a, b, c = run(plant64, 1), run(plant64, 1), run(plant64, 2)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert (a - c).abs().max() > 0.1


def _fields(step: PlantStep) -> tuple[torch.Tensor, ...]:
    return (step.measurement, step.theta, step.state, step.model_output, step.noise_variance)


def test_step_generator_overrides_reset_generator(plant64: I2RISPlant) -> None:
    plant64.reset(2, generator=gen(0))
    s1 = plant64.step(torch.zeros(2, 2, dtype=torch.float64), generator=gen(5))
    plant64.reset(2, generator=gen(7))
    s2 = plant64.step(torch.zeros(2, 2, dtype=torch.float64), generator=gen(5))
    for a, b in zip(_fields(s1), _fields(s2), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert (s1.measurement - s1.state).abs().max() > 0  # the camera noise was drawn


def test_plant_step_reports_the_step_and_stays_valid(plant64: I2RISPlant) -> None:
    """Every field of the record is the step's value (docs/method.md §2.3); a record kept from
    an earlier step is not changed by later steps, so a loop can store the history."""
    theta0 = torch.tensor([[0.4, -0.2], [-1.0, 1.5]], dtype=torch.float64)
    first = plant64.reset(2, theta0=theta0, generator=gen(11))
    kept = [t.clone() for t in _fields(first)]
    torch.testing.assert_close(first.theta, theta0, rtol=0, atol=0)
    m0 = plant64.mean(theta0)
    torch.testing.assert_close(first.model_output, m0, rtol=0, atol=0)
    torch.testing.assert_close(first.noise_variance, 0.02 * m0.abs(), rtol=0, atol=0)
    u = torch.tensor([[0.1, -0.05], [0.2, 0.0]], dtype=torch.float64)
    step = plant64.step(u)
    torch.testing.assert_close(step.theta, theta0 + u, rtol=0, atol=0)
    m1 = plant64.mean(theta0 + u)
    torch.testing.assert_close(step.model_output, m1, rtol=0, atol=0)
    torch.testing.assert_close(step.noise_variance, 0.02 * m1.abs(), rtol=0, atol=0)
    for got, buf in zip(_fields(step), (plant64.measurement, plant64.theta, plant64.state,
                                        plant64.model_output, plant64.noise_variance),
                        strict=True):
        torch.testing.assert_close(got, buf, rtol=0, atol=0)
    # W and V were drawn: state differs from the noise-free output, measurement from state
    assert (step.state - plant64.noise_free_output(step.theta)).abs().min() > 0
    assert (step.measurement - step.state).abs().min() > 0
    step.measurement.add_(100.0)  # the record's measurement is the caller's copy
    assert (plant64.measurement - step.state).abs().max() < 1.0
    for _ in range(3):
        plant64.step(u)
    for a, b in zip(_fields(first), kept, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize("noise", [None, NoiseConfig(process_coeff=0.05, camera_var=0.04)],
                         ids=["default", "custom"])
def test_output_form_noise_law_large_sample(noise: NoiseConfig | None) -> None:
    """Q_k = c |x_model| and r = camera_var of the plant's NoiseConfig (docs/method.md §2.3);
    the default is c = 0.02, r = 0.01."""
    plant = I2RISPlant.pretrained(dtype=torch.float64, noise=noise)
    c, r = (0.02, 0.01) if noise is None else (0.05, 0.04)
    assert (plant.noise.process_coeff, plant.noise.camera_var) == (c, r)
    b = 20000
    theta0 = torch.tensor([0.5, -0.3], dtype=torch.float64)
    plant.reset(b, theta0=theta0, generator=gen(3))
    u = torch.tensor([[0.1, -0.2]], dtype=torch.float64).expand(b, 2)
    step = plant.step(u)
    m = step.model_output
    torch.testing.assert_close(m, plant.mean(theta0 + u), rtol=0, atol=0)
    torch.testing.assert_close(step.noise_variance, c * m.abs(), rtol=0, atol=0)
    torch.testing.assert_close(plant.load, plant.load_term(m), rtol=0, atol=0)
    w = step.state - m - plant.load  # (B, D) the process noise W
    emp = w.var(dim=0)
    q = step.noise_variance[0]
    assert ((emp / q - 1).abs() < 0.05).all(), (emp, q)
    assert (w.mean(0).abs() < 4 * (q / b).sqrt()).all()
    v = step.measurement - step.state
    assert ((v.var(0) / r - 1).abs() < 0.05).all()


def test_output_form_without_noise_is_mean_plus_load(plant64: I2RISPlant) -> None:
    plant = I2RISPlant.pretrained(dtype=torch.float64, noise=QUIET)
    theta0 = torch.tensor([[0.2, -1.0], [2.0, 3.0]], dtype=torch.float64)
    first = plant.reset(2, theta0=theta0, generator=gen(0))
    m = plant.mean(theta0)
    torch.testing.assert_close(first.measurement,
                               m + 0.03 * m * torch.sin(10 * m * math.pi / 180), rtol=0,
                               atol=1e-12)
    torch.testing.assert_close(first.noise_variance, torch.zeros_like(m), rtol=0, atol=0)
    u = torch.tensor([[0.3, 0.1], [-0.5, 0.7]], dtype=torch.float64)
    step = plant.step(u)
    expected_theta = torch.tensor([[0.5, -0.9], [1.5, 3.5]], dtype=torch.float64)  # clipped
    torch.testing.assert_close(step.theta, expected_theta, rtol=0, atol=1e-15)
    m = plant.mean(step.theta)
    torch.testing.assert_close(step.measurement, m + plant.load_term(m), rtol=0, atol=0)
    torch.testing.assert_close(step.state, step.measurement, rtol=0, atol=0)


def test_load_units() -> None:
    plant = I2RISPlant.pretrained(cfg=PlantConfig(load_unit="deg"), dtype=torch.float64)
    x = torch.tensor([0.63, 10.0, -20.0], dtype=torch.float64)
    torch.testing.assert_close(plant.load_term(x), 0.03 * x * torch.sin(10 * x))
    rad = I2RISPlant.pretrained(dtype=torch.float64).load_term(torch.tensor(10.0,
                                                                            dtype=torch.float64))
    assert abs(float(rad) - 0.03 * 10 * math.sin(10 * 10 * math.pi / 180)) < 1e-12
    assert 0.29 < float(rad) < 0.3  # docs/method.md §2: about 0.3 deg at 10 deg


def test_increment_form_difference_load(plant64: I2RISPlant) -> None:
    cfg = PlantConfig(disturbance="increment")
    plant = I2RISPlant.pretrained(cfg=cfg, dtype=torch.float64, noise=QUIET)
    plant.reset(3, generator=gen(0))
    u = 0.1 * torch.randn(30, 3, 2, generator=gen(1), dtype=torch.float64)
    for k in range(30):
        prev, m_prev = plant.state.clone(), plant.model_output.clone()
        step = plant.step(u[k])
        m = step.model_output
        expected_load = plant.load_term(m) - plant.load_term(m_prev)
        torch.testing.assert_close(plant.load, expected_load, rtol=0, atol=0)
        torch.testing.assert_close(step.state, prev + (m - m_prev) + expected_load)
    # without noise the deterministic part equals the output form
    torch.testing.assert_close(plant.state, plant.noise_free_output(plant.theta), atol=1e-10,
                               rtol=0)


def test_increment_form_noise_accumulates(plant64: I2RISPlant) -> None:
    cfg = PlantConfig(disturbance="increment")
    plant = I2RISPlant.pretrained(cfg=cfg, dtype=torch.float64, noise=NoiseConfig(camera_var=0.0))
    b, steps = 20000, 4
    theta0 = torch.tensor([0.6, -0.6], dtype=torch.float64)
    step = plant.reset(b, theta0=theta0, generator=gen(4))
    total_q = step.noise_variance[0].clone()
    for _ in range(steps):
        step = plant.step(torch.full((b, 2), 0.05, dtype=torch.float64))
        # Q_k = c |m(theta[k+1])| in the increment form (docs/method.md §2.3)
        torch.testing.assert_close(step.noise_variance, 0.02 * plant.mean(step.theta).abs(),
                                   rtol=0, atol=0)
        total_q += step.noise_variance[0]
    torch.testing.assert_close(step.measurement, step.state, rtol=0, atol=0)  # r = 0
    walk = step.state - plant.noise_free_output(step.theta)  # sum of the W's
    assert ((walk.var(0) / total_q - 1).abs() < 0.05).all(), (walk.var(0), total_q)


def test_increment_form_state_load_pushes_every_step() -> None:
    cfg = PlantConfig(disturbance="increment", increment_load="state")
    plant = I2RISPlant.pretrained(cfg=cfg, dtype=torch.float64, noise=QUIET)
    plant.reset(2, theta0=torch.tensor([0.5, -0.5], dtype=torch.float64))
    for _ in range(5):
        prev = plant.state.clone()
        plant.step(torch.zeros(2, 2, dtype=torch.float64))
        torch.testing.assert_close(plant.state, prev + plant.load_term(prev), rtol=0, atol=1e-12)
    assert (plant.state > plant.noise_free_output(plant.theta) + 0.5).all()  # it drifted up


def test_motor_limits_hold(plant64: I2RISPlant) -> None:
    plant64.reset(64, generator=gen(0))
    for k in range(20):
        u = 3.0 * torch.randn(64, 2, generator=gen(k), dtype=torch.float64)
        plant64.step(u)
        assert (plant64.theta <= 3.5).all() and (plant64.theta >= -3.5).all()
    plant64.step(torch.full((64, 2), 100.0, dtype=torch.float64))
    assert (plant64.theta == 3.5).all()
    plant64.step(torch.full((64, 2), -1e6, dtype=torch.float64))
    assert (plant64.theta == -3.5).all()
    first = plant64.reset(2, theta0=torch.tensor([9.0, -9.0], dtype=torch.float64))
    assert plant64.theta[0].tolist() == [3.5, -3.5] and first.theta[1].tolist() == [3.5, -3.5]
    assert (plant64.limits.motor_min, plant64.limits.motor_max) == (-3.5, 3.5)


def test_custom_motor_limits() -> None:
    """The motor range is the plant's ControlLimits (docs/method.md §1), in ``step``,
    ``reset``, ``motor_angle_for`` and ``monotonicity``."""
    limits = ControlLimits(motor_min=-1.0, motor_max=2.0)
    plant = I2RISPlant.pretrained(dtype=torch.float64, noise=QUIET, limits=limits)
    assert (plant.limits.motor_min, plant.limits.motor_max) == (-1.0, 2.0)
    first = plant.reset(2, theta0=torch.tensor([[5.0, -5.0], [0.5, 1.9]], dtype=torch.float64))
    assert first.theta.tolist() == [[2.0, -1.0], [0.5, 1.9]]
    step = plant.step(torch.tensor([[-0.5, -0.5], [0.3, 0.3]], dtype=torch.float64))
    assert step.theta.tolist() == [[1.5, -1.0], [0.8, 2.0]]
    torch.testing.assert_close(step.measurement, plant.noise_free_output(step.theta), rtol=0,
                               atol=0)
    far = plant.motor_angle_for(torch.tensor([[500.0, -500.0]], dtype=torch.float64))
    assert far.tolist() == [[2.0, -1.0]]
    # inside the range the inversion is the same as with the default range
    target = torch.tensor([[5.0, -5.0]], dtype=torch.float64)
    torch.testing.assert_close(plant.noise_free_output(plant.motor_angle_for(target)), target,
                               rtol=0, atol=1e-9)
    wide = I2RISPlant.pretrained(dtype=torch.float64)
    grid = torch.linspace(-1.0, 2.0, 2001, dtype=torch.float64)[:, None].expand(-1, 2)
    expected = (torch.diff(wide.mean(grid), dim=0) / torch.diff(grid, dim=0)).min(0).values
    torch.testing.assert_close(plant.monotonicity(), expected, rtol=1e-12, atol=1e-12)


def test_motor_angle_for_inverts_the_noise_free_plant(plant64: I2RISPlant) -> None:
    target = torch.tensor([[10.0, 5.0], [-12.0, 0.0], [0.3, -7.5]], dtype=torch.float64)
    theta = plant64.motor_angle_for(target)
    torch.testing.assert_close(plant64.noise_free_output(theta), target, rtol=0, atol=1e-9)
    theta_m = plant64.motor_angle_for(target, include_load=False)
    torch.testing.assert_close(plant64.mean(theta_m), target, rtol=0, atol=1e-9)
    far = plant64.motor_angle_for(torch.tensor([[500.0, -500.0]], dtype=torch.float64))
    assert far.tolist() == [[3.5, -3.5]]
    quiet = I2RISPlant.pretrained(dtype=torch.float64, noise=QUIET)
    z = quiet.reset(3, theta0=theta).measurement
    torch.testing.assert_close(z, target, rtol=0, atol=1e-9)  # starts at rest on the target
    # A NaN target would come back as a motor limit, a plausible-looking angle.
    with pytest.raises(ValueError, match="x_target contains NaN or inf"):
        plant64.motor_angle_for(torch.tensor([[float("nan"), 0.0]], dtype=torch.float64))
    with pytest.raises(ValueError, match="iterations must be >= 1, got 0"):
        plant64.motor_angle_for(target, iterations=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtypes(dtype: torch.dtype) -> None:
    plant = I2RISPlant.pretrained(dtype=dtype)
    assert all(b.dtype == dtype for b in plant.buffers())
    z = run(plant, 1)
    assert z.dtype == dtype and plant.state.dtype == dtype and plant.theta.dtype == dtype
    ref = run(I2RISPlant.pretrained(dtype=torch.float64), 1)
    torch.testing.assert_close(z.double(), ref, rtol=1e-4, atol=1e-4)


def test_device(device: torch.device, dtype: torch.dtype) -> None:
    plant = I2RISPlant.pretrained(dtype=dtype, device=device)
    assert all(b.device.type == device.type for b in plant.buffers())
    z = run(plant, 3)
    assert z.device.type == device.type
    ref = run(I2RISPlant.pretrained(dtype=torch.float64), 3)  # CPU generator: same draws
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(z.cpu().double(), ref, rtol=tol, atol=tol)


def test_double_moves_episode_state(plant64: I2RISPlant) -> None:
    plant = I2RISPlant.pretrained(dtype=torch.float32)
    theta0 = torch.tensor([[0.3, -0.2], [1.0, 2.0], [-2.5, 0.0]])
    first = plant.reset(3, theta0=theta0, generator=gen(0))
    plant.double()
    for name in ("theta", "state", "model_output", "load", "noise_variance", "measurement",
                 "measurement_noise_var"):
        assert getattr(plant, name).dtype == torch.float64, name
    # the moved episode state holds the float32 values, and the episode goes on from there
    torch.testing.assert_close(plant.state, first.state.double(), rtol=0, atol=0)
    torch.testing.assert_close(plant.theta, first.theta.double(), rtol=0, atol=0)
    u = torch.tensor([[0.1, 0.1], [-0.2, 0.05], [0.0, -0.1]], dtype=torch.float64)
    step = plant.step(u, generator=gen(1))
    assert step.measurement.dtype == torch.float64 and step.state.dtype == torch.float64
    ref = I2RISPlant.pretrained(dtype=torch.float64)
    ref.reset(3, theta0=theta0.double())
    ref_step = ref.step(u, generator=gen(1))
    torch.testing.assert_close(step.theta, (first.theta.double() + u), rtol=0, atol=0)
    torch.testing.assert_close(step.measurement, ref_step.measurement, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(plant.measurement_noise_var,
                               torch.tensor(plant.noise.camera_var, dtype=torch.float64),
                               rtol=0, atol=1e-9)


def test_state_dict_round_trip(plant64: I2RISPlant) -> None:
    fresh = I2RISPlant(plant64.plant_state())
    fresh.load_state_dict(plant64.state_dict())
    theta = torch.linspace(-3.5, 3.5, 50, dtype=torch.float64)[:, None].expand(-1, 2)
    torch.testing.assert_close(fresh.to(torch.float64).predict(theta), plant64.predict(theta),
                               rtol=0, atol=0)


def test_input_validation(plant64: I2RISPlant) -> None:
    plant = I2RISPlant.pretrained(dtype=torch.float64)
    with pytest.raises(ValueError, match="reset"):
        plant.step(torch.zeros(1, 2, dtype=torch.float64))
    plant.reset(3)
    with pytest.raises(ValueError, match=r"u must be a tensor of shape \(3, 2\), got \(3,\)"):
        plant.step(torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="finite"):
        plant.step(torch.full((3, 2), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError, match="theta0"):
        plant.reset(3, theta0=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="batch_size"):
        plant.reset(0)


def _copy_assets(tmp_path: Path) -> Path:
    out = tmp_path / "assets"
    out.mkdir(parents=True)
    for name in (PLANT_FILE, METADATA_FILE):
        shutil.copy(ASSET_DIR / name, out / name)
    return out


def test_corrupted_assets_raise_value_error_naming_the_file(tmp_path: Path) -> None:
    good = _copy_assets(tmp_path)
    theta = torch.linspace(-3.5, 3.5, 29, dtype=torch.float64)[:, None].expand(-1, 2)
    torch.testing.assert_close(I2RISPlant.from_directory(good, dtype=torch.float64).mean(theta),
                               I2RISPlant.pretrained(dtype=torch.float64).mean(theta),
                               rtol=0, atol=0)
    # truncated plant.pt, no metadata to catch it first
    trunc = _copy_assets(tmp_path / "t")
    data = (trunc / PLANT_FILE).read_bytes()
    (trunc / PLANT_FILE).write_bytes(data[: len(data) // 2])
    (trunc / METADATA_FILE).unlink()
    with pytest.raises(ValueError, match=r"plant\.pt: cannot read plant asset"):
        I2RISPlant.from_directory(trunc)
    # same file with its metadata: the checksum catches it
    stale = _copy_assets(tmp_path / "s")
    (stale / PLANT_FILE).write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"plant\.pt: sha256 does not match plant\.json"):
        I2RISPlant.from_directory(stale)
    # garbage metadata
    badjson = _copy_assets(tmp_path / "j")
    (badjson / METADATA_FILE).write_text("{not json")
    with pytest.raises(ValueError, match=r"plant\.json"):
        I2RISPlant.from_directory(badjson)
    # a readable torch file of the wrong kind / with wrong shapes
    wrong = tmp_path / "w"
    wrong.mkdir()
    torch.save({"weights": torch.ones(3)}, wrong / PLANT_FILE)
    with pytest.raises(ValueError, match=r"plant\.pt: not an i2ris_torch plant asset"):
        I2RISPlant.from_directory(wrong)
    state = I2RISPlant.pretrained().plant_state()
    state["gmrs"][1]["covariances"] = state["gmrs"][1]["covariances"][:, :1]
    torch.save(state, wrong / PLANT_FILE)
    with pytest.raises(ValueError, match=r"plant\.pt: GMR 1 \(yaw\) is invalid"):
        I2RISPlant.from_directory(wrong)
    with pytest.raises(ValueError, match="plant asset not found"):
        I2RISPlant.from_directory(tmp_path / "missing")


def test_save_load_round_trip(tmp_path: Path, plant64: I2RISPlant) -> None:
    plant64.save(tmp_path, {"note": "test"})
    meta = json.loads((tmp_path / METADATA_FILE).read_text())
    assert meta["note"] == "test" and len(meta["plant_sha256"]) == 64
    again = I2RISPlant.from_directory(tmp_path, dtype=torch.float64, noise=QUIET)
    theta = torch.from_numpy(np.linspace(-3, 3, 13))[:, None].expand(-1, 2)
    torch.testing.assert_close(again.predict(theta), plant64.predict(theta), rtol=0, atol=0)
    assert again.noise == QUIET and again.limits == ControlLimits()
    z = again.reset(13, theta0=theta).measurement
    torch.testing.assert_close(z, plant64.noise_free_output(theta), rtol=0, atol=0)


def test_refit_reproduces_the_shipped_asset(plant64: I2RISPlant) -> None:
    refit = I2RISPlant.fit()  # default GMRConfig (K = 15) on the shipped CSV
    theta = torch.linspace(-3.5, 3.5, 141, dtype=torch.float64)[:, None].expand(-1, 2)
    torch.testing.assert_close(refit.predict(theta), plant64.predict(theta), rtol=1e-8,
                               atol=1e-8)


def test_fit_on_given_pairs_and_bad_data() -> None:
    from i2ris_torch.config import GMRConfig

    theta = np.linspace(-3, 3, 400)[:, None].repeat(2, 1)
    x = 20.0 * np.tanh(theta) + np.sin(7 * theta) * 0.1
    limits = ControlLimits(motor_min=-3.0, motor_max=3.0)
    plant = I2RISPlant.fit(GMRConfig(num_components=4, n_init=1), data=(theta, x), noise=QUIET,
                           limits=limits)
    assert plant.num_dofs == 2 and plant.gmrs[0].num_components == 4
    assert plant.noise == QUIET and plant.limits == limits
    err = plant.mean(torch.from_numpy(theta)).numpy() - 20.0 * np.tanh(theta)
    assert np.abs(err).max() < 1.5
    step = plant.reset(2, theta0=torch.tensor([[4.0, 0.5], [-4.0, -0.5]], dtype=torch.float64))
    assert step.theta.tolist() == [[3.0, 0.5], [-3.0, -0.5]]
    torch.testing.assert_close(step.measurement, plant.noise_free_output(step.theta), rtol=0,
                               atol=0)
    with pytest.raises(ValueError, match=r"theta and x must both have shape \(T, D\)"):
        I2RISPlant.fit(data=(theta, x[:, :1]))


@pytest.mark.parametrize("kwargs,match", [
    ({"limits": {"motor_min": -1.0}}, r"^limits must be a ControlLimits, got dict$"),
    ({"noise": {"camera_var": 1.0}}, r"^noise must be a NoiseConfig, got dict$"),
])
def test_settings_must_be_config_objects(kwargs, match) -> None:
    # Before: AttributeError 'dict' object has no attribute 'motor_min' at reset (limits) or
    # 'camera_var' at once (noise).
    with pytest.raises(TypeError, match=match):
        I2RISPlant.pretrained(**kwargs)


@pytest.mark.parametrize("num,error,match", [
    (0, ValueError, r"^num must be >= 2, got 0$"),
    (1, ValueError, r"^num must be >= 2, got 1$"),
    (2.5, TypeError, r"^num must be an integer, got 2\.5$"),
])
def test_monotonicity_names_num(plant64, num, error, match) -> None:
    # Before: IndexError "min(): Expected reduction dim 0 to have non-zero size".
    with pytest.raises(error, match=match):
        plant64.monotonicity(num=num)


def test_motor_angle_for_names_a_float_iterations(plant64) -> None:
    # Before: TypeError "'float' object cannot be interpreted as an integer".
    with pytest.raises(TypeError, match=r"^iterations must be an integer, got 1\.5$"):
        plant64.motor_angle_for(torch.zeros(1, 2, dtype=torch.float64), iterations=1.5)


@pytest.mark.parametrize("kwargs,error,match", [
    ({"dtype": "float64"}, TypeError,
     r"^dtype must be a floating-point torch\.dtype or None, got 'float64'$"),
    ({"device": "foo"}, ValueError, r"^device must be a valid torch device string"),
])
def test_pretrained_names_dtype_and_device(kwargs, error, match) -> None:
    # Before: "to() received an invalid combination of arguments" / a RuntimeError.
    with pytest.raises(error, match=match):
        I2RISPlant.pretrained(**kwargs)


def test_noise_floor_refuses_negative_variances_and_non_tensors() -> None:
    from i2ris_torch.noise import noise_floor

    # Before: a silent NaN, and AttributeError 'list' object has no attribute 'mean'.
    with pytest.raises(ValueError, match=r"^noise_variance must be >= 0 \(variances\), got a "
                                         r"minimum of -1$"):
        noise_floor(torch.tensor([[-1.0, 2.0]]))
    with pytest.raises(TypeError, match=r"^noise_variance must be a torch\.Tensor, got list$"):
        noise_floor([1.0, 2.0])
