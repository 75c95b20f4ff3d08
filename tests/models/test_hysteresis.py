"""The ``gmr_hysteresis`` plant (docs/method.md §10): play operator in closed form, reduction
to the static GMR at zero play, the bench loops and the coupling reproduced by the shipped
fits, asset validation, the Plant protocol, motor_angle_for, the factory and the realistic
config run shortened."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from i2ris_torch.config import GMRConfig, NoiseConfig, PlantConfig, load_config
from i2ris_torch.data import (
    REALISTIC_BENCH_CSV,
    hysteresis_width,
    load_bench_data,
    realistic_bench_config,
)
from i2ris_torch.factory import build_plant
from i2ris_torch.models.hysteresis import (
    HysteresisPlant,
    data_loop_width,
    hysteresis_asset_dir,
    play_operator,
    triangle_loop_width,
    triangle_sweep,
)
from i2ris_torch.models.plant import I2RISPlant
from i2ris_torch.types import Plant, PlantStep

ROOT = Path(__file__).resolve().parents[2]
F64 = torch.float64
QUIET = NoiseConfig(process_coeff=0.0, camera_var=0.0)
FAST_GMR = GMRConfig(num_components=6, n_init=1, max_iter=200)


@pytest.fixture(scope="module")
def realistic() -> HysteresisPlant:
    return HysteresisPlant.pretrained("realistic", dtype=F64)


@pytest.fixture(scope="module")
def realistic_data():
    return load_bench_data(REALISTIC_BENCH_CSV)


# ------------------------------------------------------------------ play operator


def test_play_operator_closed_form():
    # Up to 1, back to -1: the output lags r behind on each branch and stays flat for 2r
    # after the reversal (the dead zone).
    r = 0.2
    up = np.linspace(0.0, 1.0, 11)
    down = np.linspace(1.0, -1.0, 21)[1:]
    theta = np.concatenate([up, down])[:, None]
    p = play_operator(theta, [r])[:, 0]
    assert p[0] == 0.0
    np.testing.assert_allclose(p[2:11], up[2:] - r, atol=1e-15)  # rising branch
    flat = (down >= 1.0 - 2 * r - 1e-12)
    np.testing.assert_allclose(p[11:][flat], 1.0 - r, atol=1e-15)  # dead zone
    np.testing.assert_allclose(p[11:][~flat], down[~flat] + r, atol=1e-15)  # falling branch
    np.testing.assert_array_equal(play_operator(theta, [0.0]), theta)  # no play: identity


def test_play_operator_validates():
    with pytest.raises(ValueError, match="width"):
        play_operator(np.zeros((5, 2)), [0.1])
    with pytest.raises(ValueError, match="width"):
        play_operator(np.zeros((5, 1)), [-0.1])
    with pytest.raises(ValueError, match="theta"):
        play_operator(np.zeros(5), [0.1])


# ------------------------------------------------------------------ zero-play reduction


def test_zero_play_reduces_to_static_gmr():
    data = load_bench_data()
    hyst = HysteresisPlant.fit(FAST_GMR, data=data, play_width=(0.0, 0.0), coupled=False,
                               noise=QUIET)
    static = I2RISPlant.fit(FAST_GMR, data=data, noise=QUIET)
    assert hyst.inputs == ((0,), (1,))
    grid = torch.linspace(-3.5, 3.5, 301, dtype=F64)[:, None].expand(-1, 2)
    torch.testing.assert_close(hyst.mean(grid), static.mean(grid), rtol=0, atol=1e-9)
    # Along a closed loop the play state is the motor angle and the outputs agree.
    u = 0.15 * torch.sin(torch.arange(40, dtype=F64) / 3.0)[:, None].expand(-1, 2)
    theta0 = torch.tensor([[0.3, -0.4]], dtype=F64)
    a, b = hyst.reset(1, theta0), static.reset(1, theta0)
    for k in range(40):
        torch.testing.assert_close(hyst.play, hyst.theta, rtol=0, atol=0)
        torch.testing.assert_close(a.state, b.state, rtol=0, atol=1e-9)
        a, b = hyst.step(u[k : k + 1]), static.step(u[k : k + 1])
    # And the static plant itself has no loop, the hysteresis plant has one.
    assert triangle_loop_width(hyst, 0) == pytest.approx(0.0, abs=1e-9)


# ------------------------------------------------------------------ loops and coupling


@pytest.mark.parametrize("source", ["realistic", "default"])
def test_shipped_plant_reproduces_the_bench_loops(source):
    plant = HysteresisPlant.pretrained(source, dtype=F64)
    data = load_bench_data(REALISTIC_BENCH_CSV if source == "realistic" else None)
    for dof in range(2):
        want = data_loop_width(data.theta, data.x, dof)
        got = triangle_loop_width(plant, dof)
        assert want > 2.5
        assert abs(got - want) <= 0.2 * want, (source, dof, got, want)


def test_realistic_loop_widths_are_the_measured_size(realistic_data):
    # Rising vs falling branch 3-5 deg apart on the real robot (docs/method.md §10).
    for dof in range(2):
        assert 3.0 <= data_loop_width(realistic_data.theta, realistic_data.x, dof) <= 5.0


def test_realistic_plant_recovers_the_coupling(realistic):
    ratio = realistic_bench_config().coupling[0][1]  # 0.67: pitch from yaw / pitch own
    jac = realistic.jacobian(torch.zeros(1, 2, dtype=F64))[0]
    assert realistic.inputs == ((0, 1), (1,))  # pitch follows yaw; yaw ignores pitch
    assert jac[0, 1] / jac[0, 0] == pytest.approx(ratio, rel=0.15)
    assert jac[1, 0] == 0.0
    assert jac[0, 0] == pytest.approx(13.0, rel=0.15)
    assert jac[1, 1] == pytest.approx(21.0, rel=0.15)


def test_coupling_in_simulation(realistic):
    # Noise-free steps: moving only the yaw motor moves pitch at ~0.67 x its own slope;
    # moving only the pitch motor leaves yaw exactly where it was.
    plant = HysteresisPlant.from_directory(hysteresis_asset_dir("realistic"),
                                           PlantConfig(load_coeff=0.0), dtype=F64, noise=QUIET)
    plant.reset(1, torch.zeros(1, 2, dtype=F64))
    x0 = plant.state.clone()
    for _ in range(6):
        plant.step(torch.tensor([[0.0, 0.05]], dtype=F64))  # rising branch: no dead zone
    dx = plant.state - x0
    own = float(plant.jacobian(torch.zeros(1, 2, dtype=F64))[0, 0, 0])
    assert float(dx[0, 0]) / 0.3 == pytest.approx(0.67 * own, rel=0.2)
    y = plant.state[0, 1].clone()
    for _ in range(6):
        plant.step(torch.tensor([[0.05, 0.0]], dtype=F64))
    assert float(plant.state[0, 1]) == float(y)


def test_fit_selects_the_coupling_and_the_widths(realistic_data):
    plant = HysteresisPlant.fit(FAST_GMR, data=realistic_data)
    cfg = realistic_bench_config()
    assert plant.inputs == ((0, 1), (1,))
    for i, d in enumerate((cfg.pitch, cfg.yaw)):
        r_eff = (1 - d.stage2_weight) * d.play_rad + d.stage2_weight * d.play2_rad
        assert float(plant.play_width[i]) == pytest.approx(r_eff, rel=0.15)
    info = plant.fit_info
    assert info["coupling_identifiable"] and info["motor_corr"] < 0.1
    assert info["residual_reduction_from_other_motor"]["pitch"]["yaw"] > 0.5
    assert info["residual_reduction_from_other_motor"]["yaw"]["pitch"] < 0.05


def test_collinear_motors_cannot_be_coupled():
    data = load_bench_data()  # shared sweep chain: yaw motor = -pitch motor
    with pytest.raises(ValueError, match="collinear"):
        HysteresisPlant.fit(FAST_GMR, data=data, play_width=(0.1, 0.1), coupled=True)


# ------------------------------------------------------------------ protocol and simulation


def test_plant_protocol_and_dead_zone(realistic):
    assert isinstance(realistic, Plant)
    gen = torch.Generator().manual_seed(3)
    step = realistic.reset(4, torch.zeros(4, 2, dtype=F64), gen)
    assert isinstance(step, PlantStep) and step.measurement.shape == (4, 2)
    assert step.measurement.dtype == F64
    torch.testing.assert_close(realistic.play, -realistic.play_width.expand(4, 2))
    m0 = realistic.model_output.clone()
    # Reverse by less than the dead zone 2r: the play states and the model output stay.
    back = -1.5 * realistic.play_width.expand(4, 2).clone()
    s1 = realistic.step(back)
    torch.testing.assert_close(realistic.model_output, m0, rtol=0, atol=0)
    assert torch.isfinite(s1.state).all() and (s1.noise_variance >= 0).all()


def test_noise_is_reproducible(realistic):
    u = torch.full((2, 2), 0.05, dtype=F64)
    runs = []
    for _ in range(2):
        realistic.reset(2, None, torch.Generator().manual_seed(7))
        runs.append(realistic.step(u).measurement)
    torch.testing.assert_close(runs[0], runs[1], rtol=0, atol=0)


def test_motor_angle_for_starts_at_rest_on_the_target(realistic):
    x = torch.tensor([[5.0, -3.0], [-12.0, 10.0], [0.0, 0.0], [8.0, 8.0]], dtype=F64)
    with pytest.raises(ValueError, match="x_target contains NaN or inf"):
        realistic.motor_angle_for(torch.tensor([[float("inf"), 0.0]], dtype=F64))
    theta = realistic.motor_angle_for(x)
    realistic.reset(4, theta)
    torch.testing.assert_close(realistic.model_output + realistic.load, x, rtol=0, atol=1e-8)
    # Unreachable targets give the motor limits.
    far = realistic.motor_angle_for(torch.tensor([[500.0, -500.0]], dtype=F64))
    assert far.tolist() == [[3.5, -3.5]]


def test_step_validates(realistic):
    fresh = HysteresisPlant.pretrained(dtype=F64)
    with pytest.raises(ValueError, match="reset"):
        fresh.step(torch.zeros(1, 2, dtype=F64))
    realistic.reset(2)
    with pytest.raises(ValueError, match=r"u must be a tensor of shape \(2, 2\)"):
        realistic.step(torch.zeros(3, 2, dtype=F64))
    with pytest.raises(ValueError, match="theta0"):
        realistic.reset(2, torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="play0"):
        realistic.reset(2, None, play0=torch.zeros(5, dtype=F64))


def test_static_plant_has_no_loop():
    static = I2RISPlant.pretrained(dtype=F64)
    path = triangle_sweep(1.5, 2)
    m = static.mean(torch.as_tensor(path, dtype=F64)[:, None].expand(-1, 2))
    assert path[0] == 0.025 and path.max() == pytest.approx(1.525)
    assert abs(hysteresis_width(path, m[:, 0].numpy())) < 1e-9


# ------------------------------------------------------------------ assets


def test_asset_round_trip(tmp_path, realistic):
    realistic.save(tmp_path / "p", {"note": "test"})
    back = HysteresisPlant.from_directory(tmp_path / "p", dtype=F64)
    play = torch.randn(20, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(back.mean(play), realistic.mean(play), rtol=0, atol=0)
    assert back.inputs == realistic.inputs
    assert HysteresisPlant.asset_metadata(tmp_path / "p")["note"] == "test"
    # The fit's evidence travels with it (save dropped it unless given in the metadata).
    assert realistic.fit_info and back.fit_info == realistic.fit_info


@pytest.mark.parametrize("damage", ["no_pt", "no_json", "bad_pt", "bad_json", "stale_sha"])
def test_damaged_asset_names_the_file(tmp_path, damage):
    d = tmp_path / "asset"
    shutil.copytree(hysteresis_asset_dir("realistic"), d)
    pt, js = d / "plant.pt", d / "plant.json"
    if damage == "no_pt":
        pt.unlink()
        name = "plant.pt"
    elif damage == "no_json":
        js.unlink()
        name = "plant.json"
    elif damage == "bad_pt":
        pt.write_bytes(pt.read_bytes()[:100])
        name = "plant.pt"
    elif damage == "bad_json":
        js.write_text("{not json")
        name = "plant.json"
    else:
        torch.save({"format": "i2ris_torch.hysteresis_plant"}, pt)
        name = "plant.pt"
    with pytest.raises(ValueError, match=name):
        HysteresisPlant.from_directory(d)


def test_shipped_metadata_matches_the_shipped_csv():
    import hashlib

    meta = HysteresisPlant.asset_metadata(hysteresis_asset_dir("realistic"))
    assert meta["bench_data_sha256"] == hashlib.sha256(
        REALISTIC_BENCH_CSV.read_bytes()).hexdigest()
    assert meta["characteristics"]["coupling_ratio_yaw_from_pitch"] == 0.0


# ------------------------------------------------------------------ factory and config


def test_factory_picks_the_plant_model():
    default = build_plant(load_config(None))
    assert type(default) is I2RISPlant
    cfg = load_config(None, ["plant.model=gmr_hysteresis", "plant.bench_data=realistic"])
    plant = build_plant(cfg)
    assert isinstance(plant, HysteresisPlant) and plant.coupled
    assert plant.play_width.dtype == F64
    assert plant.fit_info == HysteresisPlant.asset_metadata()["fit"]  # the shipped asset


def test_realistic_config_runs_shortened(tmp_path):
    from i2ris_torch.experiment import run_experiment

    cfg = load_config(ROOT / "configs" / "realistic.yaml", [
        "experiment.num_points=8", "experiment.repeats=1", "experiment.references=[star]",
        "mppi.compile=false", "mpc.compile=false", "mpc.max_iterations=10",
        "experiment.timing_episodes=0",
        "experiment.tensorboard=false", "experiment.figures=false",
    ])
    assert cfg.plant.model == "gmr_hysteresis" and cfg.rbf.coupled
    assert cfg.bench == realistic_bench_config()
    res = run_experiment(cfg, tmp_path)
    assert {r["controller"] for r in res.rows} == {"MPPI", "MPC"}
    for r in res.rows:
        assert np.isfinite(float(r["rmse_pitch"])) and np.isfinite(float(r["rmse_yaw"]))


@pytest.mark.parametrize("theta", [np.full((3, 2), np.nan), np.array([[0.0, 0.0], [np.inf, 0.0]])])
def test_play_operator_refuses_non_finite_theta(theta):
    # Before: NaN came back silently (min/max against NaN keep the other operand).
    with pytest.raises(ValueError, match=r"^theta must be finite$"):
        play_operator(theta, [0.1, 0.1])
    with pytest.raises(ValueError, match=r"^initial must be finite, got \[nan, 0\.0\]$"):
        play_operator(np.zeros((3, 2)), [0.1, 0.1], initial=[np.nan, 0.0])


@pytest.mark.parametrize("args,error,match", [
    ((1.0, 1.5, 0.1), TypeError, r"^cycles must be an integer, got 1\.5$"),
    (("1.0", 1, 0.1), TypeError, r"^amplitude must be a number, got '1\.0'$"),
    ((1.0, 1, 1e-12), ValueError,
     r"^amplitude 1\.0 / step 1e-12 with cycles 1 gives 5e\+12 points; at most 1e\+07"),
    ((np.inf, 1, 0.1), ValueError, r"^amplitude inf / step 0\.1 with cycles 1 gives inf points"),
])
def test_triangle_sweep_names_bad_arguments(args, error, match):
    # Before: "can't multiply sequence by non-int of type 'float'" for cycles=1.5, and a
    # 7 TiB MemoryError for step=1e-12.
    with pytest.raises(error, match=match):
        triangle_sweep(*args)
    np.testing.assert_array_equal(triangle_sweep(1.5, np.int64(2)), triangle_sweep(1.5, 2))


@pytest.mark.parametrize("kwargs,match", [
    ({"limits": {"motor_min": -1.0}}, r"^limits must be a ControlLimits, got dict$"),
    ({"noise": {"camera_var": 1.0}}, r"^noise must be a NoiseConfig, got dict$"),
])
def test_settings_must_be_config_objects(realistic, kwargs, match):
    # Before: AttributeError at reset (limits) or in the constructor (noise).
    with pytest.raises(TypeError, match=match):
        HysteresisPlant(list(realistic.gmrs), realistic.play_width, realistic.inputs, **kwargs)


@pytest.mark.parametrize("num,error,match", [
    (0, ValueError, r"^num must be >= 2, got 0$"),
    (1, ValueError, r"^num must be >= 2, got 1$"),
    (2.5, TypeError, r"^num must be an integer, got 2\.5$"),
])
def test_monotonicity_names_num(realistic, num, error, match):
    # Before: a RuntimeError from the empty diff (0, 1) and a linspace TypeError (2.5).
    with pytest.raises(error, match=match):
        realistic.monotonicity(num=num)


@pytest.mark.parametrize("kwargs,error,match", [
    ({"iterations": 1.5}, TypeError, r"^iterations must be an integer, got 1\.5$"),
    ({"sweeps": 0}, ValueError, r"^sweeps must be >= 1, got 0$"),
    ({"sweeps": 2.5}, TypeError, r"^sweeps must be an integer, got 2\.5$"),
])
def test_motor_angle_for_names_iterations_and_sweeps(realistic, kwargs, error, match):
    # Before: "'float' object cannot be interpreted as an integer"; sweeps=0 returned zeros.
    with pytest.raises(error, match=match):
        realistic.motor_angle_for(torch.zeros(1, 2, dtype=F64), **kwargs)


def test_pretrained_names_a_string_dtype():
    with pytest.raises(TypeError, match=r"^dtype must be a floating-point torch\.dtype or None, "
                                        r"got 'float64'$"):
        HysteresisPlant.pretrained(dtype="float64")


def test_play_operator_starts_centred_on_the_first_angle():
    """``p[-1]`` defaults to ``theta[0]`` (centred in the dead zone): a path that starts away
    from 0 keeps its output there until it has moved by more than r; an explicit initial
    state is clamped into ``theta[0] ± r`` first."""
    theta = np.array([[0.5, -1.0], [0.6, -1.1], [0.75, -1.3], [0.5, -1.0]])
    p = play_operator(theta, [0.2, 0.2])
    expected = np.array([[0.5, -1.0], [0.5, -1.0], [0.55, -1.1], [0.55, -1.1]])
    np.testing.assert_allclose(p, expected, rtol=0, atol=1e-15)
    p0 = play_operator(theta, [0.2, 0.2], initial=np.zeros(2))
    np.testing.assert_allclose(p0[0], [0.3, -0.8], rtol=0, atol=1e-15)
