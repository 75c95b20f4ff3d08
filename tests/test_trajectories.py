"""The paper's five references (Fig. 4), the generalization suite and user references."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from i2ris_torch.trajectories import (
    GENERALIZATION_SUITE,
    MAX_ANGLE_DEG,
    REFERENCE_NAMES,
    SUITE_NAMES,
    TUNING_NAMES,
    TUNING_SUITE,
    ellipse,
    hold_then_move,
    lissajous,
    load_reference,
    offset_shape,
    random_smooth,
    reference_stats,
    reference_trajectory,
    resolve_references,
    rounded_polygon,
    spiral,
)

ROOT = Path(__file__).resolve().parents[1]


# --- The paper's five ------------------------------------------------------------------------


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


def _paper_point(name: str, s: float) -> tuple[float, float]:
    """The paper's references written out again, point by point, with ``math`` only."""
    a = 2.0 * math.pi * s
    if name == "horizontal_oval":
        return 10.0 * math.cos(a), 5.0 * math.sin(a)
    if name == "vertical_oval":
        return 5.0 * math.cos(a), 10.0 * math.sin(a)
    if name == "horizontal_infinity":
        return 10.0 * math.sin(a), 5.0 * math.sin(2.0 * a)
    if name == "vertical_infinity":
        return 5.0 * math.sin(2.0 * a), 10.0 * math.sin(a)
    # Star: ten equal edges between radii 10 (tips, first one up) and 5, at constant speed.
    edge = math.sqrt(10.0**2 + 5.0**2 - 2.0 * 10.0 * 5.0 * math.cos(math.pi / 5.0))
    pos = s * 10.0 * edge
    i = min(int(pos // edge), 9)
    f = pos / edge - i

    def vert(k: int) -> tuple[float, float]:
        rad = 10.0 if k % 2 == 0 else 5.0
        ang = math.pi / 2.0 + k * math.pi / 5.0
        return rad * math.cos(ang), rad * math.sin(ang)

    (x0, y0), (x1, y1) = vert(i), vert(i + 1)
    return x0 + f * (x1 - x0), y0 + f * (y1 - y0)


@pytest.mark.parametrize("name", REFERENCE_NAMES)
@pytest.mark.parametrize("T", [7, 200])
def test_paper_five_unchanged_closed_form(name, T):
    r = reference_trajectory(name, T)
    expected = [_paper_point(name, k / (T - 1)) for k in range(T)]
    np.testing.assert_allclose(r, expected, rtol=0, atol=1e-12)


# Fingerprints of the T = 200 arrays as first released: (sum, sum of squares, sum k * x).
_FINGERPRINTS = {
    "horizontal_oval": (9.999999999999943, 12537.5, -30515.856469533548),
    "vertical_oval": (5.0, 12462.5, -62524.212939067096),
    "horizontal_infinity": (0.0, 12437.5, -78773.2138567481),
    "vertical_infinity": (0.0, 12437.5, -78773.2138567481),
    "star": (10.050251256281115, 11075.131740138017, 45093.00980685153),
}


@pytest.mark.parametrize("name", REFERENCE_NAMES)
def test_paper_five_fingerprint(name):
    r = reference_trajectory(name, 200)
    k = np.arange(200)[:, None]
    got = (r.sum(), (r**2).sum(), (k * r).sum())
    np.testing.assert_allclose(got, _FINGERPRINTS[name], rtol=1e-12, atol=1e-9)


# --- Families against closed forms ------------------------------------------------------------


def test_lissajous_closed_form():
    T = 201
    r = lissajous(T, 10.0, 8.0, 3.0, 2.0, 90.0, 1.0)
    assert r.shape == (T, 2) and r.dtype == np.float64
    np.testing.assert_allclose(r[0], [10.0, 0.0], atol=1e-12)  # sin(90°) = 1, sin(0) = 0
    np.testing.assert_allclose(r[50], [0.0, 0.0], atol=1e-12)  # s = 1/4: sin(2π), sin(π)
    s = 37 / 200
    expected = [10.0 * math.sin(6.0 * math.pi * s + math.pi / 2.0),
                8.0 * math.sin(4.0 * math.pi * s)]
    np.testing.assert_allclose(r[37], expected, atol=1e-12)
    # 1:1 at phase 0 is a diagonal line; at phase 90° an ellipse.
    line = lissajous(T, 6.0, 3.0, 1.0, 1.0, 0.0, 1.0)
    np.testing.assert_allclose(line[:, 1], 0.5 * line[:, 0], atol=1e-12)
    oval = lissajous(T, 6.0, 3.0, 1.0, 1.0, 90.0, 1.0)
    np.testing.assert_allclose((oval[:, 0] / 6) ** 2 + (oval[:, 1] / 3) ** 2, 1.0, atol=1e-12)


def test_lissajous_cycles_repeat_and_speed():
    r = lissajous(201, 10.0, 8.0, 3.0, 2.0, 30.0, 2.0)
    np.testing.assert_allclose(r[:101], r[100:], atol=1e-9)  # two identical figures
    # Steps of a sampled sine A sin(kh): 2A sin(h/2) cos((k + 1/2) h), largest next to a zero
    # crossing on a sample: A sin(h), h = 2π f c / (T - 1).
    st = reference_stats(lissajous(401, 10.0, 8.0, 1.0, 1.0, 90.0, 1.0))
    peak_yaw = st["peak_delta_deg_per_step"][1]
    assert peak_yaw == pytest.approx(8.0 * math.sin(2.0 * math.pi / 400), rel=1e-9)


def _retrace_gap(r: np.ndarray) -> float:
    """Smallest over K of max_k |r[k] - r[K - k]|: ~0 when the curve retraces itself."""
    T = len(r)
    gaps = []
    for K in range(T // 4, 2 * T - 2 - T // 4):
        k = np.arange(max(0, K - T + 1), min(T, K + 1))
        gaps.append(np.abs(r[k] - r[K - k]).max())
    return float(min(gaps))


def test_lissajous_degenerate_phases_and_suite_members_are_not():
    assert _retrace_gap(lissajous(601, 12.0, 10.0, 2.0, 3.0, 30.0)) < 1e-9
    assert _retrace_gap(lissajous(601, 12.0, 10.0, 2.0, 3.0, 90.0)) < 1e-9
    assert _retrace_gap(lissajous(601, 12.0, 10.0, 1.0, 2.0, 45.0)) < 1e-9
    for name in ("lissajous_3x2", "lissajous_fast"):
        assert _retrace_gap(reference_trajectory(name, 601)) > 1.0, name


def test_ellipse_and_circle():
    r = ellipse(101, 15.0, 15.0, 1.0, 30.0)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 15.0, rtol=1e-12)
    np.testing.assert_allclose(r[0], [15.0 * math.cos(math.pi / 6), 7.5], atol=1e-12)
    np.testing.assert_allclose(r[0], r[-1], atol=1e-12)


@pytest.mark.parametrize("sides", [3, 4, 6])
def test_sharp_polygon_vertices_at_radius(sides):
    m = 25  # samples per side, so that vertex j is point j * m
    r = rounded_polygon(sides * m + 1, sides, 12.0, 1.0, 20.0, 1.0)
    ang = np.radians(20.0) + 2.0 * np.pi * np.arange(sides + 1) / sides
    verts = 12.0 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    np.testing.assert_allclose(r[::m], verts, atol=1e-9)
    assert np.linalg.norm(r, axis=1).max() == pytest.approx(12.0, rel=1e-12)
    # Between vertices the points lie on the chords: constant steps of the side length / m.
    step = np.linalg.norm(np.diff(r, axis=0), axis=1)
    np.testing.assert_allclose(step, 2.0 * 12.0 * math.sin(math.pi / sides) / m, rtol=1e-9)


def test_rounded_polygon_sides_corners_and_circle():
    R, n, sharp = 12.0, 6, 0.5
    apothem = R * math.cos(math.pi / n)
    rho = (1.0 - sharp) * apothem
    r = rounded_polygon(2001, n, R, sharp, 90.0, 1.0)
    # Every point is inside every side's line, and the sides are reached.
    normals = np.radians(90.0) + (2 * np.arange(n) + 1) * math.pi / n
    proj = r @ np.stack([np.cos(normals), np.sin(normals)])
    assert proj.max() == pytest.approx(apothem, rel=1e-9)
    assert (proj <= apothem + 1e-9).all()
    # Perimeter: n sides of the polygon of arc centres plus one full circle of radius rho.
    perim = 2.0 * n * (apothem - rho) * math.tan(math.pi / n) + 2.0 * math.pi * rho
    assert reference_stats(r)["path_length_deg"] == pytest.approx(perim, rel=1e-6)
    # The corner's middle (first point) is at the arc centre's radius plus rho.
    assert np.linalg.norm(r[0]) == pytest.approx((apothem - rho) / math.cos(math.pi / n) + rho)
    # sharpness 0: the inscribed circle; the curvature is 1/rho on the arcs.
    circ = rounded_polygon(500, n, R, 0.0, 90.0, 1.0)
    np.testing.assert_allclose(np.linalg.norm(circ, axis=1), apothem, rtol=1e-12)
    assert reference_stats(r)["peak_curvature_per_deg"] == pytest.approx(1.0 / rho, rel=1e-3)


def test_spiral_closed_form():
    T = 121
    r = spiral(T, 0.0, 12.0, 3.0, 0.0)
    k = np.arange(T)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 12.0 * k / (T - 1), atol=1e-12)
    np.testing.assert_allclose(r[-1], [12.0, 0.0], atol=1e-9)  # three whole turns
    np.testing.assert_allclose(r[10], [0.0, 1.0], atol=1e-12)  # s = 1/12: quarter turn, r = 1
    inward = spiral(T, 15.0, 3.0, 2.0, -90.0)
    np.testing.assert_allclose(inward[0], [0.0, -15.0], atol=1e-12)
    assert (np.diff(np.linalg.norm(inward, axis=1)) < 0).all()
    # Curvature of an Archimedean spiral at its centre: 2 / b with b = dr/dθ.
    b = 12.0 / (2.0 * math.pi * 3.0)
    st = reference_stats(spiral(2001, 0.0, 12.0, 3.0))
    assert st["peak_curvature_per_deg"] == pytest.approx(2.0 / b, rel=1e-2)


def test_offset_shape():
    base = ellipse(200, 10.0, 5.0)
    moved = offset_shape(base, 8.0, -6.0)
    np.testing.assert_allclose(moved - [8.0, -6.0], base, rtol=0, atol=1e-14)
    np.testing.assert_allclose(reference_stats(moved)["centre_deg"], (8.0, -6.0), atol=1e-3)
    with pytest.raises(ValueError, match="beyond"):
        offset_shape(base, 35.0, 0.0)


def test_hold_then_move_exact_holds():
    T, d = 120, 8
    targets = [(0.0, 0.0), (5.0, 1.0), (-3.0, 7.0), (2.5, -4.0)]
    r = hold_then_move(T, targets, d)
    bounds = [0, 30, 60, 90, 120]
    for j, tgt in enumerate(targets):
        start = bounds[j] + (d if j else 0)
        seg = r[start : bounds[j + 1]]
        assert (seg == np.array(tgt)).all()  # exactly, not to rounding
        if j:
            assert (r[bounds[j]] == np.array(targets[j - 1])).all()
            move = r[bounds[j] : bounds[j] + d + 1]
            p, q = np.array(targets[j - 1]), np.array(targets[j])
            t = (move - p) @ (q - p) / ((q - p) @ (q - p))
            np.testing.assert_allclose(move, p + t[:, None] * (q - p), atol=1e-12)  # on the line
            assert (np.diff(t) > 0).all()
            assert t[d // 2] == pytest.approx(0.5, abs=1e-12)  # σ(1/2) = 1/2
    # Peak speed of a minimum-jerk move: 1.875 d / steps (sampled at τ = 1/2 ± 1/(2·steps)).
    long = hold_then_move(400, [(0.0, 0.0), (10.0, 0.0)], 50)
    peak = reference_stats(long)["peak_speed_deg_per_step"]
    assert peak == pytest.approx(1.875 * 10 / 50, rel=2e-3)
    with pytest.raises(ValueError, match="shorter than"):
        hold_then_move(20, targets, 8)


def test_random_smooth_reproducible_band_limited():
    a = random_smooth(200, 1, 3, 12.0)
    np.testing.assert_array_equal(a, random_smooth(200, 1, 3, 12.0))
    assert np.abs(a - random_smooth(200, 2, 3, 12.0)).max() > 1.0
    np.testing.assert_allclose(a[0], a[-1], atol=1e-9)  # closed
    assert np.abs(a).max(axis=0) == pytest.approx([12.0, 12.0], rel=1e-3)
    assert (np.abs(a) <= 12.0 + 1e-9).all()
    spec = np.abs(np.fft.rfft(a[:-1], axis=0))  # one period: T - 1 samples
    assert spec[4:].max() < 1e-9 * spec.max()  # nothing above 3 cycles per episode
    assert (spec[1:4].max(axis=0) > 1.0).all()
    assert spec[0].max() < 1e-9 * spec.max()  # no constant term
    # The shape depends on the seed only: T = 401 passes through the T = 201 points.
    np.testing.assert_allclose(random_smooth(401, 5, 4, 9.0)[::2], random_smooth(201, 5, 4, 9.0),
                               atol=1e-12)


# --- reference_stats ---------------------------------------------------------------------------


@pytest.mark.parametrize("n,R", [(50, 4.0), (200, 15.0)])
def test_stats_circle(n, R):
    r = ellipse(n + 1, R, R, 1.0)  # n steps per lap, step angle h = 2π/n
    st = reference_stats(r)
    h = 2.0 * math.pi / n
    assert st["peak_speed_deg_per_step"] == pytest.approx(2.0 * R * math.sin(h / 2), rel=1e-12)
    assert st["mean_speed_deg_per_step"] == pytest.approx(2.0 * R * math.sin(h / 2), rel=1e-12)
    # Central differences on a circle give 1 / (R cos²(h/2)) = (1 + tan²(h/2)) / R: 1/R to
    # h²/4 relative at leading order, within h²/2 for h < 1.
    assert st["peak_curvature_per_deg"] == pytest.approx(1.0 / (R * math.cos(h / 2) ** 2), rel=1e-9)
    assert st["peak_curvature_per_deg"] == pytest.approx(1.0 / R, rel=h**2 / 2)
    # Pitch peaks on samples; yaw's peaks are samples when 4 | n, else half a step away.
    yaw_amp = R if n % 4 == 0 else R * math.cos(h / 2)
    assert st["amplitude_deg"] == pytest.approx((R, yaw_amp), rel=1e-12)


def test_stats_line_corner_and_holds():
    line = np.stack([0.3 * np.arange(20), -0.4 * np.arange(20)], axis=1)
    st = reference_stats(line)
    assert st["peak_speed_deg_per_step"] == pytest.approx(0.5)
    assert st["peak_delta_deg_per_step"] == pytest.approx((0.3, 0.4))
    assert st["peak_curvature_per_deg"] < 1e-9
    assert st["amplitude_deg"] == pytest.approx((0.3 * 19 / 2, 0.4 * 19 / 2))
    # A right-angle corner hit by a sample, steps of L: |r'| = L/√2, |r' × r''| = L², κ = 2√2/L.
    L = 0.5
    corner = np.array([[-2 * L, 0.0], [-L, 0.0], [0.0, 0.0], [0.0, L], [0.0, 2 * L]])
    assert reference_stats(corner)["peak_curvature_per_deg"] == pytest.approx(2 * math.sqrt(2) / L)
    # Holds (zero speed) and a stop-and-reverse are skipped, not divided by ~0.
    still = np.zeros((10, 2))
    st = reference_stats(still)
    assert st["peak_speed_deg_per_step"] == 0.0 and st["peak_curvature_per_deg"] == 0.0
    back = np.array([[0.0, 0.0], [1.0, 1e-12], [2.0, 0.0], [1.0, -1e-12], [1.0, -1e-12]])
    assert math.isfinite(reference_stats(back)["peak_curvature_per_deg"])
    assert reference_stats(back)["peak_curvature_per_deg"] < 1e-6


# --- The suite ---------------------------------------------------------------------------------


def test_suite_names():
    assert len(SUITE_NAMES) >= 10
    assert SUITE_NAMES == tuple(GENERALIZATION_SUITE)
    assert not set(SUITE_NAMES) & set(REFERENCE_NAMES)


@pytest.mark.parametrize("name", SUITE_NAMES)
def test_suite_member(name):
    r = reference_trajectory(name, 200)
    assert r.shape == (200, 2) and r.dtype == np.float64 and np.isfinite(r).all()
    assert np.abs(r).max() <= MAX_ANGLE_DEG
    np.testing.assert_array_equal(r, GENERALIZATION_SUITE[name](200))  # deterministic
    assert reference_trajectory(name, 30).shape == (30, 2)


def test_suite_spans_slow_to_fast_and_smooth_to_cornered():
    st = {n: reference_stats(reference_trajectory(n, 200)) for n in SUITE_NAMES}
    speed = [s["peak_speed_deg_per_step"] for s in st.values()]
    assert sum(v >= 0.6 for v in speed) >= 3 and max(speed) >= 1.0 and min(speed) < 0.4
    amp = max(max(s["max_abs_deg"]) for s in st.values())
    assert amp >= 15.0
    polys = [s["peak_curvature_per_deg"] for n, s in st.items() if n.startswith("polygon")]
    assert max(polys) >= 3.0  # sharp corners
    assert st["large_circle_15deg"]["peak_curvature_per_deg"] == pytest.approx(1 / 15, rel=1e-3)


def test_suite_resolves_by_name():
    refs = resolve_references(["lissajous_3x2", "star", "random_smooth_s1"], 200)
    assert list(refs) == ["lissajous_3x2", "star", "random_smooth_s1"]
    np.testing.assert_array_equal(refs["lissajous_3x2"], lissajous(200, 10.0, 8.0, 3.0, 2.0))


def test_generalization_config_runs_the_suite():
    cfg = yaml.safe_load((ROOT / "configs" / "generalization.yaml").read_text())
    exp = cfg["experiment"]
    assert set(exp["references"]) == set(SUITE_NAMES)
    assert exp["num_points"] == 200 and exp["repeats"] == 5
    assert "seed" not in exp
    assert tuple(exp["tuning_references"]) == REFERENCE_NAMES  # tuned on the paper's five only
    assert {c["type"] for c in exp["controllers"]} == {"mppi", "mpc"}
    tuned = yaml.safe_load((ROOT / "configs" / "tuned.yaml").read_text())
    for section in ("gmr", "rbf", "kalman", "cost", "mppi", "mpc"):
        assert cfg[section] == tuned[section], section


def test_tuning_suite_is_disjoint_and_named_by_tuned_yaml():
    assert TUNING_NAMES == tuple(TUNING_SUITE) and len(TUNING_NAMES) == 6
    assert all(n.startswith("tune_") for n in TUNING_NAMES)
    assert not set(TUNING_NAMES) & (set(REFERENCE_NAMES) | set(SUITE_NAMES))
    for name in TUNING_NAMES:
        r = reference_trajectory(name, 200)
        assert r.shape == (200, 2) and np.isfinite(r).all() and np.abs(r).max() <= MAX_ANGLE_DEG
        np.testing.assert_array_equal(resolve_references([name], 200)[name], r)
        assert reference_trajectory(name, 30).shape == (30, 2)  # shortened runs still build
    # The pentagon is the sharp rounded polygon of radius 11 deg, one lap.
    np.testing.assert_array_equal(reference_trajectory("tune_pentagon_sharp", 200),
                                  rounded_polygon(200, 5, 11.0, 1.0, 0.0, 1.0))
    tuned = yaml.safe_load((ROOT / "configs" / "tuned.yaml").read_text())["experiment"]
    assert tuple(tuned["tuning_references"]) == TUNING_NAMES
    assert not set(tuned["tuning_references"]) & set(tuned.get("references", REFERENCE_NAMES))


# --- User references -------------------------------------------------------------------------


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
    with pytest.raises(ValueError, match="unknown reference"):
        reference_trajectory("circle", 10)
    with pytest.raises(ValueError, match="NaN"):
        resolve_references(["m"], 10, {"m": [[0, float("nan")], [1, 1]]})


# --- Bad arguments: one error naming the argument ------------------------------------------

BAD_BUILDER_CALLS = [
    # (id, call, exception, message start)
    ("num_points str", lambda: lissajous("abc"), TypeError, "num_points must be an integer"),
    ("num_points None", lambda: ellipse(None), TypeError, "num_points must be an integer"),
    ("num_points float", lambda: spiral(20.5), TypeError, "num_points must be an integer"),
    ("num_points 1", lambda: rounded_polygon(1), ValueError, "num_points must be an integer >= 2"),
    ("amplitude str", lambda: lissajous(50, amp_pitch_deg="10"), TypeError,
     "amp_pitch_deg must be a number"),
    ("cycles None", lambda: ellipse(50, cycles=None), TypeError, "cycles must be a number"),
    ("turns str", lambda: spiral(50, turns="3"), TypeError, "turns must be a number"),
    ("radius nan", lambda: rounded_polygon(50, radius_deg=math.nan), ValueError,
     "radius_deg must be finite"),
    ("offset str", lambda: offset_shape(ellipse(20), "1", 0.0), TypeError,
     "pitch_deg must be a number"),
    ("amplitude bool", lambda: random_smooth(50, amplitude_deg=True), TypeError,
     "amplitude_deg must be a number"),
    ("seed negative", lambda: random_smooth(seed=-1), ValueError, "seed must be >= 0"),
    ("seed float", lambda: random_smooth(seed=1.5), TypeError, "seed must be an integer"),
    ("seed str", lambda: random_smooth(seed="a"), TypeError, "seed must be an integer"),
    ("ragged targets", lambda: hold_then_move(50, [[0, 0], [1]], 2), ValueError,
     r"targets must be \(K >= 1, 2\) points"),
    ("transition str", lambda: hold_then_move(50, [[0, 0], [1, 1]], "2"), TypeError,
     "transition_steps must be a number"),
    ("name list", lambda: reference_trajectory(["star"]), TypeError,
     "name must be a reference name"),
    ("names None", lambda: resolve_references(None, 20), TypeError,
     "names must be a sequence of reference names"),
    ("names int entry", lambda: resolve_references([5], 20), TypeError,
     "reference names must be strings"),
    ("custom list", lambda: resolve_references(["star"], 20, custom=[1, 2]), TypeError,
     "custom must be a mapping"),
    ("path None", lambda: load_reference(None), TypeError,
     r"path must be a path \(str or os.PathLike\)"),
    ("min speed nan", lambda: reference_stats(ellipse(20), min_speed_deg_per_step=math.nan),
     ValueError, "min_speed_deg_per_step must be finite"),
    ("min speed negative", lambda: reference_stats(ellipse(20), min_speed_deg_per_step=-1.0),
     ValueError, "min_speed_deg_per_step must be >= 0"),
]


@pytest.mark.parametrize("call,exc,msg", [c[1:] for c in BAD_BUILDER_CALLS],
                         ids=[c[0] for c in BAD_BUILDER_CALLS])
def test_bad_builder_arguments_are_named(call, exc, msg):
    with pytest.raises(exc, match=f"^{msg}"):
        call()


def test_valid_builder_arguments_still_accepted():
    # numpy scalars, integer amplitudes, integer-valued floats for counts, seed 0, speed 0.
    np.testing.assert_array_equal(lissajous(np.int64(20), np.float64(10.0), 10),
                                  lissajous(20, 10.0, 10.0))
    assert rounded_polygon(20, 4.0).shape == (20, 2)
    np.testing.assert_array_equal(random_smooth(20, np.int64(3)), random_smooth(20, 3))
    assert reference_stats(ellipse(20), min_speed_deg_per_step=0.0)["peak_curvature_per_deg"] > 0


def test_binary_csv_names_the_file(tmp_path):
    p = tmp_path / "bin.csv"
    p.write_bytes(b"pitch,yaw\n\xa3\xff,1\n")
    with pytest.raises(ValueError, match=f"^{p}: cannot read the reference CSV"):
        load_reference(p)
    # A bad byte beyond the first read buffer is not reported as a non-numeric value.
    p.write_bytes(b"pitch,yaw\n" + b"1,2\n" * 5000 + b"\xa3,1\n")
    with pytest.raises(ValueError, match=f"^{p}: cannot read the reference CSV"):
        load_reference(p)


@pytest.mark.parametrize("source", ["custom", "csv", "unused custom"])
def test_user_references_are_held_to_the_angle_bound(source, tmp_path):
    """As the built-ins: a custom or CSV curve beyond ±MAX_ANGLE_DEG is refused, naming it
    (one out to 1e6 deg ran and reported an RMSE of 1e6)."""
    big = [[0.0, 0.0], [1e6, 1.0]]
    if source == "csv":
        p = tmp_path / "far.csv"
        p.write_text("pitch,yaw\n0,0\n1e6,1\n")
        names, custom, where = [str(p)], None, str(p)
    else:
        names = ["star"] if source == "unused custom" else ["mine"]
        custom, where = {"mine": big}, "experiment.custom_references.mine"
    with pytest.raises(ValueError, match=rf"^{where}: the curve reaches 1000000.00 deg, "
                                         rf"beyond ±{MAX_ANGLE_DEG} deg"):
        resolve_references(names, 20, custom)
    # The bound itself is allowed.
    edge = resolve_references(["e"], 20, {"e": [[0.0, 0.0], [MAX_ANGLE_DEG, -MAX_ANGLE_DEG]]})
    assert np.abs(edge["e"]).max() == MAX_ANGLE_DEG
