"""The plant oracle (docs/method.md §10): exact tracking where the increment limit allows,
reversals across the play band, the one-way coupling, and its refusals."""

from __future__ import annotations

import math

import pytest
import torch

from i2ris_torch.config import ControlLimits, NoiseConfig, PlantConfig
from i2ris_torch.control.oracle import PlantOracle
from i2ris_torch.models.hysteresis import HysteresisPlant
from i2ris_torch.models.plant import I2RISPlant
from i2ris_torch.sim import simulate
from i2ris_torch.trajectories import ellipse
from i2ris_torch.types import Controller

F64 = torch.float64
QUIET = NoiseConfig(process_coeff=0.0, camera_var=0.0)
NO_LOAD = PlantConfig(load_coeff=0.0)


def _run(plant, ref: torch.Tensor):  # noqa: ANN001, ANN202
    oracle = PlantOracle(plant, ControlLimits())
    assert isinstance(oracle, Controller)
    return simulate(plant, oracle, ref.unsqueeze(0), target="preview", feedback="measurement",
                    theta0=plant.motor_angle_for(ref[:1]),
                    plant_generator=torch.Generator().manual_seed(0))


def test_static_plant_tracked_exactly():
    """Without noise and with a slow reference every point is within one increment: the
    noise-free output hits it to the search's resolution."""
    plant = I2RISPlant.pretrained(dtype=F64, noise=QUIET)
    ref = torch.as_tensor(ellipse(100, 8.0, 5.0, 1.0), dtype=F64)
    sim = _run(plant, ref)
    assert sim.error.abs().max() < 1e-3  # deg


def test_hysteresis_reversal_crosses_the_play_band():
    """The pitch reverses at the oval's ends; a one-step search would see every increment
    inside the band as equally bad and stall there (the tip then drifts away by the oval's
    amplitude). The oracle crosses the band within a few steps and tracks again."""
    plant = HysteresisPlant.pretrained("realistic", dtype=F64, noise=QUIET, cfg=NO_LOAD)
    ref = torch.as_tensor(ellipse(200, 10.0, 5.0, 1.0), dtype=F64)
    sim = _run(plant, ref)
    err = sim.error[0].abs()  # (T - 1, D)
    assert err.max() < 1.0  # deg: stalls lost up to 20 deg
    assert err.median() < 1e-3
    # Crossing the band 2r costs about 2r / a steps of error at each of the two reversals.
    steps_off = int((err[:, 0] > 1e-2).sum())
    r = float(plant.play_width[0])
    assert steps_off <= 2 * math.ceil(2 * r / ControlLimits().max_increment) + 4


def test_coupled_pitch_follows_with_the_yaw_motor():
    """Pitch depends on both motors (one-way coupling): hold pitch at 0 deg while yaw sweeps;
    the pitch motor must move against the yaw motor's effect."""
    plant = HysteresisPlant.pretrained("realistic", dtype=F64, noise=QUIET, cfg=NO_LOAD)
    assert plant.coupled
    n = 80
    yaw = torch.linspace(0.0, 8.0, n, dtype=F64)
    ref = torch.stack([torch.zeros(n, dtype=F64), yaw], -1)
    sim = _run(plant, ref)
    assert sim.error[0, 10:].abs().max() < 1e-2
    dpitch = sim.theta[0, -1, 0] - sim.theta[0, 0, 0]
    assert dpitch < -0.05  # the pitch motor compensates the yaw motor's pull


def test_refuses_increment_form_and_bad_settings():
    plant = I2RISPlant.pretrained(dtype=F64, cfg=PlantConfig(disturbance="increment"))
    with pytest.raises(ValueError, match="output form"):
        PlantOracle(plant)
    ok = I2RISPlant.pretrained(dtype=F64)
    for kw, msg in (({"grid": 4}, "grid"), ({"rounds": 0}, "rounds"), ({"reach": 0.5}, "reach")):
        with pytest.raises(ValueError, match=msg):
            PlantOracle(ok, **kw)


def _script():  # noqa: ANN202
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "eval" / "oracle_bound.py"
    spec = importlib.util.spec_from_file_location("oracle_bound_script", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_reversal_window_marks_the_travel_after_a_reversal():
    mod = _script()
    u = torch.tensor([0.1, 0.1, -0.05, -0.05, -0.05, -0.05, 0.0, -0.1, 0.2], dtype=F64)
    win = mod.reversal_window(u.view(1, -1, 1), torch.tensor([0.12], dtype=F64))[0, :, 0]
    # Reversal at step 2; travel 0, 0.05, 0.10 < 0.12, then 0.15; a zero move keeps the
    # direction; the reversal at step 8 opens a new window.
    assert win.tolist() == [False, False, True, True, True, False, False, False, True]


def test_script_rejects_bad_input(tmp_path, capsys):
    from pathlib import Path

    mod = _script()
    smoke = str(Path(__file__).resolve().parents[2] / "configs" / "smoke.yaml")
    assert mod.main([str(tmp_path / "missing.yaml")]) == 2
    assert mod.main([smoke, "--repeats", "0"]) == 2
    assert mod.main([smoke, "--references", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error:") for line in err)
    assert "nope" in err[2]


@pytest.mark.parametrize("kw, error, match", [
    ({"reach": math.nan}, ValueError, "reach must be a finite number >= 1"),
    ({"reach": math.inf}, ValueError, "reach must be a finite number >= 1"),
    ({"grid": 401.0}, TypeError, "grid must be an integer"),
    ({"rounds": 1.5}, TypeError, "rounds must be an integer"),
    ({"limits": {"max_increment": 0.2}}, TypeError, "limits must be a ControlLimits"),
])
def test_bad_settings_are_refused_at_construction(kw, error, match):
    """A NaN reach gave NaN increments that would have gone to the plant."""
    plant = I2RISPlant.pretrained()
    with pytest.raises(error, match=f"^{match}"):
        PlantOracle(plant, **kw)


def test_bad_targets_and_an_unreset_plant_are_errors():
    plant = I2RISPlant.pretrained()
    oracle = PlantOracle(plant)
    with pytest.raises(ValueError, match=r"^call plant\.reset"):
        oracle(torch.zeros(2, 2), torch.ones(2, 2))
    plant.reset(2)
    for target, match in ((torch.zeros(3, 2), "target must have shape"),
                          (torch.zeros(2, 3), "target must have shape"),
                          (torch.full((2, 2), math.nan), "target contains NaN or inf")):
        with pytest.raises(ValueError, match=f"^{match}"):
            oracle(torch.zeros(2, 2), target)
    with pytest.raises(TypeError, match=r"^target must be a torch\.Tensor"):
        oracle(torch.zeros(2, 2), [[0.0, 0.0], [0.0, 0.0]])
    assert oracle(torch.zeros(2, 2), torch.ones(2, 5, 2)).u.shape == (2, 2)
