"""The five references of SPEC §8 and user references."""

from __future__ import annotations

import numpy as np
import pytest

from i2ris_torch.trajectories import (
    REFERENCE_NAMES,
    load_reference,
    reference_trajectory,
    resolve_references,
)


@pytest.mark.parametrize("name", REFERENCE_NAMES)
def test_shape_closed_and_finite(name):
    r = reference_trajectory(name, 200)
    assert r.shape == (200, 2) and np.isfinite(r).all()
    np.testing.assert_allclose(r[0], r[-1], atol=1e-9)


@pytest.mark.parametrize(
    "name,amp",
    [
        ("horizontal_oval", (10, 5)),
        ("vertical_oval", (5, 10)),
        ("horizontal_infinity", (10, 5)),
        ("vertical_infinity", (5, 10)),
    ],
)
def test_amplitudes(name, amp):
    r = reference_trajectory(name, 2001)
    np.testing.assert_allclose(np.abs(r).max(0), amp, rtol=1e-4)


def test_star_radii_and_uniform_spacing():
    r = reference_trajectory("star", 2001)
    rad = np.linalg.norm(r, axis=1)
    assert rad.max() == pytest.approx(10.0, rel=1e-3)
    assert rad.min() == pytest.approx(5.0, rel=1e-3)  # the inner vertices are the closest points
    step = np.linalg.norm(np.diff(r, axis=0), axis=1)
    # Uniform in arc length except where a sample straddles a vertex.
    assert np.median(step) == pytest.approx(step.max(), rel=1e-6)


def test_ovals_are_ellipses():
    r = reference_trajectory("horizontal_oval", 100)
    np.testing.assert_allclose((r[:, 0] / 10) ** 2 + (r[:, 1] / 5) ** 2, 1.0, atol=1e-12)


def test_user_csv_and_yaml_points(tmp_path):
    p = tmp_path / "line.csv"
    p.write_text("pitch,yaw\n0,0\n1,2\n2,4\n")
    np.testing.assert_allclose(load_reference(p), [[0, 0], [1, 2], [2, 4]])
    refs = resolve_references(["star", "mine", str(p)], 50, {"mine": [[0, 0], [1, 1]]})
    assert list(refs) == ["star", "mine", "line"]
    assert refs["mine"].shape == (2, 2)


@pytest.mark.parametrize(
    "text,msg",
    [("a,b\n1,2\n", "columns"), ("pitch,yaw\n1,x\n", "non-numeric"), ("pitch,yaw\n1,2\n", ">= 2")],
)
def test_bad_csv(tmp_path, text, msg):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(ValueError, match=msg):
        load_reference(p)


def test_unknown_name():
    with pytest.raises(ValueError, match="unknown reference"):
        resolve_references(["circle"], 10)
    with pytest.raises(ValueError, match="NaN"):
        resolve_references(["m"], 10, {"m": [[0, float("nan")], [1, 1]]})
