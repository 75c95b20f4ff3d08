"""Property-based tests (hypothesis, issue 7): config parsing, GMR/RBF shapes and dtypes,
and the MPPI softmin weights.

The config properties are generated from the dataclasses' own field bounds (``_num(...)``
metadata), so every bounded numeric field of every section is covered, including fields
added later.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from i2ris_torch.config import ConfigError, MPPIConfig, RunConfig, dump_config, load_config
from i2ris_torch.control.mppi import softmin_weights
from i2ris_torch.models.gmr import GaussianMixtureRegression
from i2ris_torch.models.rbf import RBFIdentifier

SETTINGS = settings(max_examples=25, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


def _bounded_numeric_fields(cls: type, prefix: str = "") -> list[tuple[str, type, dict]]:
    """(dotted key, int or float, bounds) of every bounded numeric field under ``cls``."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(tp):
            out += _bounded_numeric_fields(tp, key + ".")
            continue
        if typing.get_origin(tp) in (typing.Union, types.UnionType):
            inner = [a for a in typing.get_args(tp) if a is not type(None)]
            tp = inner[0] if len(inner) == 1 else None
        bounds = {k: v for k, v in f.metadata.items() if k in ("gt", "ge", "lt", "le")}
        if tp in (int, float) and bounds:
            out.append((key, tp, bounds))
    return out


FIELDS = _bounded_numeric_fields(RunConfig)


def test_field_table_covers_the_issue_keys():
    keys = {k for k, _, _ in FIELDS}
    for key in ("mppi.num_samples", "mppi.horizon", "mppi.temperature", "mppi.noise_std",
                "mpc.horizon", "gmr.num_components", "rbf.num_basis",
                "noise.process_coeff", "noise.camera_var", "limits.max_increment",
                "kalman.process_noise", "experiment.dropout_rate"):
        assert key in keys, key


def _valid_value(tp: type, b: dict) -> st.SearchStrategy:
    lo = b.get("gt", b.get("ge"))
    hi = b.get("lt", b.get("le"))
    if tp is int:
        lo_i = -10**6 if lo is None else (math.floor(lo) + 1 if "gt" in b else math.ceil(lo))
        hi_i = lo_i + 10**4 if hi is None else (math.ceil(hi) - 1 if "lt" in b else
                                                math.floor(hi))
        return st.integers(lo_i, hi_i)
    lo_f = -1e6 if lo is None else lo
    hi_f = lo_f + 1e6 if hi is None else hi
    # A float32 run (the default) also needs the value in float32's range (test_config.py).
    return st.floats(lo_f, hi_f, exclude_min="gt" in b, exclude_max="lt" in b,
                     allow_nan=False, allow_infinity=False, allow_subnormal=False).filter(
        lambda v: v == 0.0 or abs(v) >= np.finfo(np.float32).tiny)


def _invalid_value(tp: type, b: dict) -> st.SearchStrategy:
    """Numbers outside the bounds, and NaN/inf (never valid for a numeric field)."""
    options = [st.sampled_from([".nan", ".inf", "-.inf"])]
    if tp is int:
        options.append(st.floats(0.01, 0.99).map(lambda f: f"{f + 3:.2f}"))  # not integral
    for op, bound in b.items():
        if op in ("gt", "ge"):
            below = (st.integers(int(math.ceil(bound)) - 10**4, int(math.ceil(bound)) - 1)
                     if tp is int else
                     st.floats(bound - 1e6, bound, allow_nan=False)
                     .filter(lambda v, b=bound, op=op: not (v > b if op == "gt" else v >= b)))
            options.append(below.map(repr))
        else:
            above = (st.integers(int(math.floor(bound)) + 1, int(math.floor(bound)) + 10**4)
                     if tp is int else
                     st.floats(bound, bound + 1e6, allow_nan=False)
                     .filter(lambda v, b=bound, op=op: not (v < b if op == "lt" else v <= b)))
            options.append(above.map(repr))
    return st.one_of(options)


def _get(cfg, dotted: str):
    for part in dotted.split("."):
        cfg = getattr(cfg, part)
    return cfg


@st.composite
def valid_overrides(draw) -> dict[str, int | float]:
    chosen = draw(st.lists(st.sampled_from(FIELDS), min_size=1, max_size=4,
                           unique_by=lambda f: f[0]))
    return {key: draw(_valid_value(tp, b)) for key, tp, b in chosen}


@SETTINGS
@given(valid_overrides())
def test_valid_overrides_round_trip(tmp_path_factory, values):
    # Cross-field rule of MPPIConfig: noise_std_min <= noise_std_max (its own test is in
    # tests/control/test_mppi_search.py).
    lo = values.get("mppi.noise_std_min", MPPIConfig().noise_std_min)
    hi = values.get("mppi.noise_std_max", MPPIConfig().noise_std_max)
    assume(lo <= hi)
    cfg = load_config(None, [f"{k}={v!r}" for k, v in values.items()])
    for key, value in values.items():
        got = _get(cfg, key)
        assert got == value and type(got) is type(value), (key, value, got)
    # The resolved config written to a run folder reads back equal.
    path = tmp_path_factory.mktemp("cfg") / "config.yaml"
    path.write_text(dump_config(cfg))
    assert load_config(path) == cfg


@SETTINGS
@given(st.sampled_from(FIELDS).flatmap(
    lambda f: st.tuples(st.just(f[0]), _invalid_value(f[1], f[2]))))
def test_invalid_numbers_rejected_naming_the_key(item):
    key, text = item
    with pytest.raises(ConfigError) as info:
        load_config(None, [f"{key}={text}"])
    assert info.value.key == key, (key, text, str(info.value))
    assert key in str(info.value)


@SETTINGS
@given(st.sampled_from(FIELDS).flatmap(
    lambda f: st.tuples(st.just(f[0]), _invalid_value(f[1], f[2]))))
def test_invalid_numbers_in_a_file_name_file_and_key(tmp_path_factory, item):
    key, text = item
    *sections, leaf = key.split(".")
    yaml_text = ""
    for depth, s in enumerate(sections):
        yaml_text += "  " * depth + f"{s}:\n"
    yaml_text += "  " * len(sections) + f"{leaf}: {text}\n"
    path = tmp_path_factory.mktemp("cfg") / "bad.yaml"
    path.write_text(yaml_text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.key == key and str(info.value).startswith(f"{path}: {key}: ")


# ------------------------------------------------------------------------------------------
# GMR and RBF: shapes and dtypes over random leading batch shapes
# ------------------------------------------------------------------------------------------

DTYPES = st.sampled_from([torch.float32, torch.float64])
BATCH = st.lists(st.integers(1, 4), min_size=0, max_size=3).map(tuple)


@SETTINGS
@given(k=st.integers(1, 5), d_in=st.integers(1, 2), d_out=st.integers(1, 2), batch=BATCH,
       dtype=DTYPES, seed=st.integers(0, 2**16))
def test_gmr_shapes_and_dtypes(k, d_in, d_out, batch, dtype, seed):
    rng = np.random.default_rng(seed)
    d = d_in + d_out
    w = rng.uniform(0.2, 1.0, size=k)
    a = rng.normal(size=(k, d, d))
    cov = a @ a.transpose(0, 2, 1) / d + 0.3 * np.eye(d)
    module = GaussianMixtureRegression(torch.tensor(w / w.sum()),
                                       torch.tensor(rng.normal(0, 1.5, size=(k, d))),
                                       torch.tensor(cov), d_in).to(dtype)
    x = torch.from_numpy(rng.normal(0, 3, size=batch + (d_in,))).to(dtype)
    mean, var = module.predict(x)
    assert mean.shape == batch + (d_out,) and var.shape == batch + (d_out,)
    assert mean.dtype == dtype and var.dtype == dtype
    assert torch.isfinite(mean).all() and (var > 0).all()
    torch.testing.assert_close(module(x), mean, rtol=0, atol=0)
    flat = module(x.reshape(-1, d_in)).reshape(batch + (d_out,))
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(mean, flat, rtol=tol, atol=tol)


@pytest.fixture(scope="module")
def shipped_identifier() -> RBFIdentifier:
    return RBFIdentifier.pretrained(dtype=torch.float64)


@SETTINGS
@given(b=st.integers(1, 3), middle=st.lists(st.integers(1, 3), max_size=2).map(tuple),
       dtype=DTYPES, seed=st.integers(0, 2**16), broadcast_x=st.booleans())
def test_rbf_shapes_and_dtypes(shipped_identifier, b, middle, dtype, seed, broadcast_x):
    g = torch.Generator().manual_seed(seed)
    ident = shipped_identifier.to(dtype)
    ident.reset(b)
    D = ident.num_dofs
    shape = (b, *middle, D)
    u = (0.1 * torch.randn(shape, generator=g, dtype=torch.float64)).to(dtype)
    # x either full-shaped or (B, 1.., D), broadcast against u (MPPI rolls (B, M, D) states).
    x_shape = (b, *([1] * len(middle)), D) if broadcast_x else shape
    x = (20 * torch.randn(x_shape, generator=g, dtype=torch.float64)).to(dtype)
    nxt, f = ident(x, u), ident.f_hat(x, u)
    assert nxt.shape == shape and f.shape == shape
    assert nxt.dtype == dtype and f.dtype == dtype
    assert torch.isfinite(nxt).all()
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(nxt, x + f * u, rtol=tol, atol=tol)
    # Each episode uses its own weights: episode 0 alone gives the same numbers.
    ident.reset(1)
    alone = ident(x[:1], u[:1])
    torch.testing.assert_close(alone, nxt[:1], rtol=tol, atol=tol)
    ident.to(torch.float64)


# ------------------------------------------------------------------------------------------
# MPPI softmin weights
# ------------------------------------------------------------------------------------------

COST = st.one_of(
    st.floats(-1e8, 1e8, allow_nan=False, allow_infinity=False),
    st.floats(-1.0, 1.0),  # small spreads too
    st.sampled_from([math.nan, math.inf, -math.inf]),
)


@st.composite
def cost_arrays(draw):
    shape = (draw(st.integers(1, 3)), draw(st.integers(1, 40)), draw(st.integers(1, 2)))
    return draw(arrays(np.float64, shape, elements=COST))


@SETTINGS
@given(costs=cost_arrays(), log_lam=st.floats(math.log(1e-6), math.log(1e3)), dtype=DTYPES,
       per_column=st.booleans())
def test_softmin_weights_properties(costs, log_lam, dtype, per_column):
    c = torch.from_numpy(costs).to(dtype)
    B, M, D = c.shape
    lam: torch.Tensor | float = math.exp(log_lam)
    if per_column:  # a (B, 1, D) temperature, as the adaptive search returns
        lam = torch.full((B, 1, D), lam, dtype=dtype)
    w, ess, valid = softmin_weights(c, lam)
    finite = torch.isfinite(c)
    assert w.shape == (B, M, D) and ess.shape == (B, D) and valid.shape == (B, D)
    assert w.dtype == dtype
    assert torch.isfinite(w).all() and torch.isfinite(ess).all()
    assert (w >= 0).all()
    assert (w[~finite] == 0).all()  # NaN / +-inf costs get weight exactly 0
    assert torch.equal(valid, finite.any(1))
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    sums = w.sum(1)
    torch.testing.assert_close(sums[valid], torch.ones_like(sums[valid]), rtol=0,
                               atol=tol * M)
    assert (w.sum(1)[~valid] == 0).all() and (ess[~valid] == 0).all()
    n_finite = finite.sum(1).to(dtype)
    assert ((ess[valid] >= 1 - tol * M) & (ess[valid] <= n_finite[valid] * (1 + tol))).all()
    # The lowest finite cost gets the largest weight.
    masked = torch.where(finite, c, torch.full_like(c, math.inf))
    best = masked.argmin(1, keepdim=True)
    w_best = w.gather(1, best).squeeze(1)
    assert (w_best[valid] >= w.amax(1)[valid] * (1 - tol)).all()
