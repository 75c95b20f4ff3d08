"""Bench-data generator (docs/method.md §2) and the shipped data set."""

from __future__ import annotations

import math
import runpy
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from i2ris_torch.config import BenchDataConfig, ConfigError, DoFBenchConfig, load_config
from i2ris_torch.data import (
    CSV_COLUMNS,
    DEFAULT_BENCH_CSV,
    generate_bench_data,
    hysteresis,
    hysteresis_width,
    load_bench_data,
    motor_sweeps,
)

ROOT = Path(__file__).resolve().parents[2]  # the repository (tests/data/ -> tests/ -> root)


def _script_main(name: str):
    """``main`` of ``train/<name>.py``, loaded without running it as ``__main__``."""
    return runpy.run_path(str(ROOT / "train" / f"{name}.py"), run_name=f"train_{name}")["main"]


@pytest.fixture(scope="module")
def default_data():
    return generate_bench_data(BenchDataConfig())


def test_make_bench_data_reproduces_shipped_csv_bytes(tmp_path: Path) -> None:
    out = tmp_path / "bench.csv"
    assert _script_main("make_bench_data")(["--out", str(out)]) == 0
    assert out.read_bytes() == DEFAULT_BENCH_CSV.read_bytes()


def test_shipped_csv_matches_generator_values(default_data) -> None:
    shipped = load_bench_data()
    assert len(shipped) == len(default_data) <= 5000  # package data stays small
    # printed with 6 (rad) and 4 (deg) decimals: half a unit of the last digit
    np.testing.assert_allclose(shipped.theta, default_data.theta, rtol=0, atol=5.01e-7)
    np.testing.assert_allclose(shipped.x, default_data.x, rtol=0, atol=5.01e-5)
    np.testing.assert_allclose(shipped.time, default_data.time, rtol=0, atol=5.01e-2)
    assert DEFAULT_BENCH_CSV.read_text().splitlines()[0] == ",".join(CSV_COLUMNS)


def test_generator_is_deterministic_and_seeded(default_data) -> None:
    again = generate_bench_data(BenchDataConfig())
    np.testing.assert_array_equal(again.x, default_data.x)
    other = generate_bench_data(BenchDataConfig(seed=1))
    np.testing.assert_array_equal(other.theta, default_data.theta)
    np.testing.assert_array_equal(other.x_true, default_data.x_true)
    assert np.abs(other.x - default_data.x).max() > 0.1


def test_motor_signal_is_continuous_and_in_range(default_data) -> None:
    theta = default_data.theta
    assert np.abs(theta).max() <= 3.5
    # largest sweep speed: 2 pi f_max q_max = 2.07 rad/s -> 0.207 rad per 0.1 s sample
    bound = 2 * math.pi * 0.1 * 3.3 / 10.0
    assert np.abs(np.diff(theta, axis=0)).max() <= bound * 1.001
    assert theta[0].tolist() == [0.0, 0.0] and np.abs(theta[-1]).max() == 0.0
    np.testing.assert_array_equal(theta[:, 1], -theta[:, 0])  # yaw sweeps the other way
    np.testing.assert_allclose(np.diff(default_data.time), 0.1, atol=1e-12)


def test_sweeps_with_bias_and_offset_are_bridged_without_jumps() -> None:
    cfg = BenchDataConfig(bias=0.3, offset_rad=0.4, amplitudes_rad=(2.0, 0.8),
                          frequencies_hz=(0.05,), cycles=2.0)
    q = motor_sweeps(cfg)
    sweep_step = 2 * math.pi * 0.05 * 2.0 / 10.0
    bridge_step = cfg.bridge_speed_rad_s / cfg.rate_hz
    assert np.abs(np.diff(q)).max() <= max(sweep_step, bridge_step) * 1.001
    assert q[0] == 0.0 and q[-1] == 0.0


def test_first_sweep_follows_the_decaying_sine_formula() -> None:
    cfg = BenchDataConfig()
    q = motor_sweeps(cfg)
    f = cfg.frequencies_hz[0]
    t = np.arange(int(cfg.cycles / f * cfg.rate_hz)) / cfg.rate_hz
    expected = cfg.amplitudes_rad[0] * np.exp(-0.2 * f * t) * np.sin(2 * np.pi * f * t)
    np.testing.assert_allclose(q[: t.size], expected, rtol=0, atol=1e-12)
    # a decaying sawtooth follows the sines of the first amplitude
    start = int(sum(cfg.cycles / fr * cfg.rate_hz for fr in cfg.frequencies_hz))
    seg = q[start : start + int(cfg.cycles / f * cfg.rate_hz)]
    ramp = np.diff(seg[:5])
    np.testing.assert_allclose(ramp, ramp[0], rtol=1e-2)  # straight ramp, not a sine


def test_calibration_to_the_documented_facts(default_data) -> None:
    """docs/method.md §2.1: centre slope about 20 deg/rad, about ±45 deg near ±3 rad, 0.5 deg
    camera noise on the recorded angle."""
    theta, x_true = default_data.theta, default_data.x_true
    for i in range(2):
        centre = np.abs(theta[:, i]) < 0.3
        slope = np.polyfit(theta[centre, i], x_true[centre, i], 1)[0]
        assert 17.0 <= slope <= 23.0, f"dof {i}: centre slope {slope:.2f} deg/rad"
        near_end = np.abs(theta[:, i]) > 2.8
        assert 38.0 <= np.abs(x_true[near_end, i]).max() <= 50.0
    noise = default_data.x - x_true
    np.testing.assert_allclose(noise.std(axis=0), 0.5, rtol=0.05)


def test_hysteresis_width_dead_zone_and_stages(default_data) -> None:
    for i in range(2):
        width = hysteresis_width(default_data.theta[:, i], default_data.x_true[:, i])
        assert 2.0 <= width <= 4.0, f"dof {i}: loop width {width:.2f} deg"
    # dead zone: right after every reversal the tip does not move (cable slack)
    theta, x = default_data.theta[:, 0], default_data.x_true[:, 0]
    step = np.diff(theta)
    reversals = np.nonzero(np.sign(step[1:]) * np.sign(step[:-1]) < 0)[0] + 1
    # (where the first motor step after the reversal is inside the narrowest play band; the
    # fast sawtooth turns by more than that in one sample)
    cfg = DoFBenchConfig()
    inside = np.abs(step[reversals]) < 2 * cfg.play_rad * (1 - cfg.asymmetry)
    assert inside.sum() >= 20
    assert np.all(np.abs(np.diff(x)[reversals[inside]]) < 1e-12)
    # multi-stage: a small loop is narrower than a large one (the second play stage)
    t = np.arange(4000) / 10.0

    def width_for(amplitude: float) -> float:
        th = amplitude * np.sin(2 * np.pi * 0.02 * t)
        return hysteresis_width(th, hysteresis(th, cfg), window_rad=0.05, bin_rad=0.05)

    small, large = width_for(0.25), width_for(2.0)
    assert 0.0 < small < 0.8 * large, (small, large)


def test_rising_and_falling_branches_are_asymmetric() -> None:
    cfg = DoFBenchConfig()
    t = np.arange(4000) / 10.0
    th = 2.5 * np.sin(2 * np.pi * 0.02 * t)
    x = hysteresis(th, cfg)
    at_plus = hysteresis_width(th - 1.0, x, window_rad=0.1)
    at_minus = hysteresis_width(th + 1.0, x, window_rad=0.1)
    assert at_plus > 1.2 * at_minus, (at_plus, at_minus)
    sym = hysteresis(th, replace(cfg, asymmetry=0.0))
    np.testing.assert_allclose(
        hysteresis_width(th - 1.0, sym, window_rad=0.1),
        hysteresis_width(th + 1.0, sym, window_rad=0.1), rtol=0.02,
    )


def test_load_errors_name_the_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.csv"
    with pytest.raises(ValueError, match="nope.csv"):
        load_bench_data(missing)
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="bad.csv.*expected columns"):
        load_bench_data(bad)
    broken = tmp_path / "broken.csv"
    broken.write_text(",".join(CSV_COLUMNS) + "\n0.0,1,2,x,4\n0.1,1,2,3,4\n")
    with pytest.raises(ValueError, match="broken.csv"):
        load_bench_data(broken)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="waveforms"):
        BenchDataConfig(waveforms=("square",))
    with pytest.raises(ValueError, match="amplitudes_rad"):
        BenchDataConfig(amplitudes_rad=(1.0, -2.0))
    with pytest.raises(ConfigError, match="bench.pitch.asymmetry"):
        load_config(None, ["bench.pitch.asymmetry=1.5"])
    cfg = load_config(None, ["bench.frequencies_hz=[0.05]", "bench.seed=3"])
    assert cfg.bench.frequencies_hz == (0.05,) and cfg.bench.seed == 3


def test_generate_bench_data_names_a_dict_config():
    # Before: AttributeError 'dict' object has no attribute 'pitch'.
    with pytest.raises(TypeError, match=r"^cfg must be a BenchDataConfig, got dict$"):
        generate_bench_data({"seed": 1})
