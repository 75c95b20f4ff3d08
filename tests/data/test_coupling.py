"""Bench generator with cross-coupling and independent excitation (docs/method.md §10): the
defaults are untouched (byte-identical CSV), the coupling acts where documented (closed form),
the realistic data set is reproducible from its config and has the measured figures."""

from __future__ import annotations

import dataclasses
import runpy
from pathlib import Path

import numpy as np
import pytest

from i2ris_torch.config import BenchDataConfig, ConfigError, load_config
from i2ris_torch.data import (
    DEFAULT_BENCH_CSV,
    REALISTIC_BENCH_CSV,
    generate_bench_data,
    hysteresis,
    hysteresis_width,
    load_bench_data,
    motor_angles,
    motor_sweeps,
    play_output,
    realistic_bench_config,
    single_motor_segment,
    tip_envelope,
)

ROOT = Path(__file__).resolve().parents[2]


def test_default_bench_csv_is_byte_identical(tmp_path):
    # The additive options leave the shipped file as it was (train/make_bench_data.py).
    main = runpy.run_path(str(ROOT / "train" / "make_bench_data.py"), run_name="train_mbd")["main"]
    out = tmp_path / "bench.csv"
    assert main(["--out", str(out)]) == 0
    assert out.read_bytes() == DEFAULT_BENCH_CSV.read_bytes()


def test_explicit_identity_coupling_is_the_default():
    base = BenchDataConfig()
    same = dataclasses.replace(base, coupling=((1.0, 0.0), (0.0, 1.0)), excitation="shared")
    assert generate_bench_data(same).to_csv_text() == generate_bench_data(base).to_csv_text()
    np.testing.assert_array_equal(motor_sweeps(base, 1.0, 0.0), motor_sweeps(base))


def test_realistic_csv_is_reproduced_from_its_config(tmp_path):
    cfg = load_config(ROOT / "configs" / "realistic.yaml")
    assert cfg.bench == realistic_bench_config()
    text = generate_bench_data(cfg.bench).to_csv_text()
    assert text.encode("ascii") == REALISTIC_BENCH_CSV.read_bytes()


def test_coupling_acts_on_the_play_outputs_before_the_envelope():
    cfg = dataclasses.replace(realistic_bench_config(), camera_noise_std_deg=0.0)
    data = generate_bench_data(cfg)
    c = np.asarray(cfg.coupling)
    p = np.stack([play_output(data.theta[:, 0], cfg.pitch),
                  play_output(data.theta[:, 1], cfg.yaw)], axis=1)
    q = p @ c.T
    np.testing.assert_allclose(data.x_true[:, 0], tip_envelope(q[:, 0], cfg.pitch), atol=1e-12)
    np.testing.assert_allclose(data.x_true[:, 1], tip_envelope(q[:, 1], cfg.yaw), atol=1e-12)
    # One-way: yaw is its own motor's hysteresis exactly.
    np.testing.assert_allclose(data.x_true[:, 1], hysteresis(data.theta[:, 1], cfg.yaw),
                               atol=1e-12)


def test_coupling_recovered_from_the_data():
    # Pitch moves with the yaw motor at ~C[0][1] x its own slope (yaw-only part of the
    # recording); yaw does not move with the pitch motor (pitch-only part).
    cfg = realistic_bench_config()
    data = load_bench_data(REALISTIC_BENCH_CSV)
    pitch_only, yaw_only = (single_motor_segment(data.theta, i) for i in (0, 1))

    def slope(seg: slice, motor: int, dof: int) -> float:
        th, x = data.theta[seg, motor], data.x[seg, dof]
        centre = np.abs(th) < 0.8
        return float(np.polyfit(th[centre], x[centre], 1)[0])

    own = slope(pitch_only, 0, 0)
    cross = slope(yaw_only, 1, 0)
    assert own == pytest.approx(cfg.pitch.gain_deg_per_rad, rel=0.15)
    assert cross / own == pytest.approx(cfg.coupling[0][1], rel=0.15)
    assert abs(slope(pitch_only, 0, 1)) < 0.2  # deg/rad: noise only
    assert slope(yaw_only, 1, 1) == pytest.approx(cfg.yaw.gain_deg_per_rad, rel=0.15)


def test_independent_excitation_makes_the_encoders_uncorrelated():
    cfg = realistic_bench_config()
    theta = motor_angles(cfg)
    assert abs(np.corrcoef(theta.T)[0, 1]) < 0.1
    shared = motor_angles(BenchDataConfig())
    assert np.corrcoef(shared.T)[0, 1] == pytest.approx(-1.0)
    # Three parts, each starting at rest: pitch alone, yaw alone, both.
    p_seg, y_seg = single_motor_segment(theta, 0), single_motor_segment(theta, 1)
    assert p_seg.start == 0 and (theta[p_seg, 1] == 0).all()
    assert (theta[y_seg, 0] == 0).all() and y_seg.start < y_seg.stop < theta.shape[0]
    joint = theta[y_seg.stop:]
    assert (np.diff(joint, axis=0) != 0).all(axis=1).mean() > 0.8
    assert np.abs(np.diff(theta, axis=0)).max() < 0.3  # no jumps


def test_realistic_data_has_the_measured_figures():
    cfg = realistic_bench_config()
    data = load_bench_data(REALISTIC_BENCH_CSV)
    for i in range(2):
        seg = single_motor_segment(data.theta, i)
        assert 3.0 <= hysteresis_width(data.theta[seg, i], data.x[seg, i]) <= 5.0
    assert cfg.camera_noise_std_deg == 0.3
    assert cfg.pitch.gain_deg_per_rad == 13.0 and cfg.yaw.gain_deg_per_rad == 21.0
    assert cfg.pitch.gain_deg_per_rad * cfg.coupling[0][1] == pytest.approx(8.7, abs=0.05)


def test_single_motor_segment_closed_form():
    theta = np.array([[0, 0], [1, 0], [2, 0], [2, 1], [2, 2], [3, 3]], dtype=float)
    assert single_motor_segment(theta, 0) == slice(0, 3)
    assert single_motor_segment(theta, 1) == slice(2, 5)
    with pytest.raises(ValueError, match="dof"):
        single_motor_segment(theta, 2)


def test_new_options_are_validated():
    with pytest.raises(ConfigError, match="coupling"):
        BenchDataConfig(coupling=((1.0, 0.0),))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="excitation"):
        load_config(None, ["bench.excitation=random"])
    with pytest.raises(ConfigError, match="joint_frequency_ratio"):
        BenchDataConfig(joint_frequency_ratio=0.0)
    with pytest.raises(ValueError, match="frequency_scale"):
        motor_sweeps(BenchDataConfig(), frequency_scale=0.0)
