"""Frozen dataclass configs for every component, and the YAML loader.

Nothing else in the library reads YAML. Every dataclass validates itself on construction
(``ValueError`` naming the field); :func:`load_config` turns a YAML file plus dotted
overrides into a :class:`RunConfig` and raises a single :class:`ConfigError` naming the file
and the full dotted key for any problem: unknown key (with the closest valid key), wrong
type, out-of-range value, NaN/inf, empty file, YAML syntax error, missing file, duplicate key.

Bounds live in field metadata (``gt``, ``ge``, ``lt``, ``le``) so that the rules are written
once and used by both the constructor and the loader.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

__all__ = [
    "ConfigError",
    "is_plain_name",
    "ControlLimits",
    "NoiseConfig",
    "DoFBenchConfig",
    "BenchDataConfig",
    "GMRConfig",
    "PlantConfig",
    "RBFConfig",
    "KalmanConfig",
    "CostConfig",
    "MPPIConfig",
    "MPCConfig",
    "EstimatorConfig",
    "ControllerSpec",
    "ExperimentConfig",
    "RunConfig",
    "load_config",
    "config_to_dict",
    "dump_config",
    "from_dict",
]


class ConfigError(ValueError):
    """A configuration problem; the message names the file (if any) and the dotted key."""

    def __init__(self, message: str, *, key: str | None = None, path: str | None = None):
        self.detail = message
        self.key = key
        self.path = path
        where = ""
        if path is not None:
            where += f"{path}: "
        if key is not None:
            where += f"{key}: "
        super().__init__(where + message)


#: Seeds are torch generator seeds: 64-bit, and ``manual_seed`` overflows at 2**63 and above.
SEED_LIMIT = 2**63
#: Seeds handed to scikit-learn (GMM and k-means fits): its ``random_state`` stops at 2**32.
SKLEARN_SEED_LIMIT = 2**32


#: Longest horizon (steps) a controller config accepts. The rollouts are Python loops over the
#: horizon, unrolled into the compiled graphs, and the paper's horizon is 20; at 1e9 the MPC
#: ran out of memory with no message. Also the longest L-BFGS history.
HORIZON_LIMIT = 1000


def is_plain_name(name: str) -> bool:
    """Whether ``name`` can name a folder or a tag level inside another: not blank, no ``/``,
    ``\\`` or NUL, not dots only (a path that would leave the folder it is made in)."""
    return bool(name.strip()) and not any(c in name for c in "/\\\0") and name.strip(".") != ""


def _num(default: float | int | None, **bounds: float) -> Any:
    """A numeric field with bounds (``gt``, ``ge``, ``lt``, ``le``) kept in its metadata."""
    return field(default=default, metadata=bounds)


_BOUND_OPS = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}


def _in_bounds(op: str, value: float, bound: float) -> bool:
    return {"gt": value > bound, "ge": value >= bound, "lt": value < bound,
            "le": value <= bound}[op]


def _convert(key: str, value: Any, tp: Any, meta: Mapping[str, Any], coerce: bool) -> Any:
    """The one type walker: check ``value`` against annotation ``tp`` and the field's bounds.

    With ``coerce`` (values read from YAML) mappings become dataclasses, lists become tuples,
    numeric strings become floats (PyYAML reads ``1e-9`` as a string) and integral floats
    become ints; without it (dataclass construction) the value must already have the type.
    Returns the converted value; raises :class:`ConfigError` naming ``key``.
    """
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):  # type: ignore[arg-type]
            return value
        if coerce and isinstance(value, Mapping):
            return _build(tp, value, key)  # type: ignore[arg-type]
        expected = "a mapping" if coerce else f"a {tp.__name__}"  # type: ignore[union-attr]
        raise ConfigError(f"expected {expected}, got {value!r}", key=key)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(key, value, inner[0], meta, coerce)
    if origin is Literal:
        if value not in args:
            close = difflib.get_close_matches(str(value), [str(a) for a in args], n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"must be one of {list(args)}, got {value!r}{hint}", key=key)
        return value
    if origin in (tuple, Sequence, list) or tp in (tuple, list):
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            raise ConfigError(f"expected a list, got {value!r}", key=key)
        elem = args[0] if args else Any
        return tuple(_convert(f"{key}[{i}]", v, elem, {}, coerce) for i, v in enumerate(value))
    if origin in (Mapping, dict) or tp is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"expected a mapping, got {value!r}", key=key)
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"expected true/false, got {value!r}", key=key)
        return value
    if tp in (int, float):
        return _number(key, value, tp, meta, coerce)
    if tp is str and not isinstance(value, str):
        raise ConfigError(f"expected a string, got {value!r}", key=key)
    return value


def _number(key: str, value: Any, tp: type, meta: Mapping[str, Any], coerce: bool) -> Any:
    kind = "an integer" if tp is int else "a number"
    if coerce and tp is float and isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise ConfigError(f"expected a number, got {value!r}", key=key) from None
    if coerce and tp is int and isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"expected {kind}, got {value!r}", key=key)
    if tp is int and not isinstance(value, int):
        raise ConfigError(f"expected an integer, got {value!r}", key=key)
    if not math.isfinite(value):
        raise ConfigError(f"must be finite, got {value!r}", key=key)
    for op, bound in meta.items():
        if op in _BOUND_OPS and not _in_bounds(op, value, bound):
            raise ConfigError(f"must be {_BOUND_OPS[op]} {bound}, got {value!r}", key=key)
    return float(value) if coerce and tp is float else value


class _Validated:
    """Mixin: every field checked by :func:`_convert` in ``__post_init__`` (ConfigError, a
    ValueError, naming the field); subclasses add cross-field checks with :func:`_fail`."""

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            _convert(f.name, getattr(self, f.name), hints[f.name], f.metadata, coerce=False)


def _fail(key: str, message: str) -> typing.NoReturn:
    raise ConfigError(message, key=key)


# --------------------------------------------------------------------------------------------
# Component configs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ControlLimits(_Validated):
    """Actuator limits (``docs/method.md`` §1), one set per run: every controller keeps
    ``|u| <= max_increment`` and, when the motor angle is given, ``motor_min <= theta +
    cumsum(u) <= motor_max``; the plant clips its motor angle to the same range."""

    max_increment: float = _num(0.2, gt=0.0)
    motor_min: float = -3.5
    motor_max: float = 3.5

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.motor_min >= self.motor_max:
            _fail("motor_min", f"must be < motor_max, got {self.motor_min} >= {self.motor_max}")


@dataclass(frozen=True)
class NoiseConfig(_Validated):
    """The one noise model (``docs/method.md`` §2), shared by the plant, the identifier's
    Kalman measurement variance and the tip-angle estimator.

    Process noise ``W_k ~ N(0, process_coeff·|x_model|)`` [deg^2] (the paper's ``Q_k``), camera
    noise ``V_k ~ N(0, camera_var)`` [deg^2].

    The upper bounds (5000x and 1e6x the paper's values) keep the noise a tracking problem:
    at either bound its std already exceeds the ±40° workspace, and far beyond it
    (``process_coeff`` 1e30) the identifier's measurement variance overflows float32 mid-run.
    """

    process_coeff: float = _num(0.02, ge=0.0, le=100.0)
    camera_var: float = _num(0.01, ge=0.0, le=1e4)


@dataclass(frozen=True)
class DoFBenchConfig(_Validated):
    """Hysteresis generator parameters for one DoF (docs/method.md §2).

    Two generalised play (backlash) operators act on the motor angle ``phi = theta -
    motor_offset_rad``; their outputs are mixed ``p = (1 - w) p1 + w p2`` and pass through the
    saturation envelope ``x = S tanh(g p / S) + offset_deg``. The play half-widths vary along
    the motor range, ``r(phi) = r (1 + asymmetry tanh(phi / asymmetry_scale_rad))``, so the
    rising branch is flatter than the falling one (asymmetric branches); the play itself is
    the dead zone at reversal (cable slack) and the second, wider stage makes the loop shape
    change with amplitude. Loop width near the centre ~ 2 g ((1 - w) r1 + w r2) deg.
    """

    gain_deg_per_rad: float = _num(20.0, gt=0.0)  # g: slope near the centre [deg/rad]
    saturation_deg: float = _num(58.0, gt=0.0)  # S: ~±45 deg near ±3 rad
    play_rad: float = _num(0.05, ge=0.0)  # r1: first play stage half-width [rad]
    play2_rad: float = _num(0.15, ge=0.0)  # r2: second play stage half-width [rad]
    stage2_weight: float = _num(0.3, ge=0.0, le=1.0)  # w
    asymmetry: float = _num(0.3, ge=0.0, lt=1.0)
    asymmetry_scale_rad: float = _num(1.5, gt=0.0)
    offset_deg: float = 0.0
    motor_offset_rad: float = 0.0
    first_direction: Literal["up", "down"] = "up"  # sign of the motor sweeps for this DoF


def _default_yaw_bench() -> DoFBenchConfig:
    return DoFBenchConfig(
        gain_deg_per_rad=18.5, saturation_deg=55.0, play_rad=0.06, play2_rad=0.18,
        stage2_weight=0.25, asymmetry=0.2, offset_deg=1.5, first_direction="down",
    )


@dataclass(frozen=True)
class BenchDataConfig(_Validated):
    """Synthetic free-motion bench data (docs/method.md §2).

    One sweep per (amplitude, waveform, frequency), in that nesting order:
    ``q = q_max exp(-decay f t) (w(2 pi f t) + bias) + offset_rad`` with ``w`` = sin or a
    continuous (triangular) sawtooth of rise fraction ``sawtooth_width``, sampled at
    ``rate_hz`` for ``cycles`` periods. Sweeps are joined by ramps at ``bridge_speed_rad_s``
    wherever one would not start where the previous ended (docs/method.md §11: no jumps).
    """

    seed: int = _num(0, ge=0, lt=SEED_LIMIT)
    rate_hz: float = _num(10.0, gt=0.0)
    amplitudes_rad: tuple[float, ...] = (3.3, 1.2)
    waveforms: tuple[str, ...] = ("sine", "sawtooth")
    frequencies_hz: tuple[float, ...] = (0.05, 0.1)
    cycles: float = _num(3.0, gt=0.0)
    decay: float = _num(0.2, ge=0.0)
    bias: float = 0.0  # the "a" of the sweep formula
    offset_rad: float = 0.0  # q_offset
    sawtooth_width: float = _num(0.5, gt=0.0, lt=1.0)
    bridge_speed_rad_s: float = _num(0.5, gt=0.0)
    camera_noise_std_deg: float = _num(0.5, ge=0.0)
    motor_range_rad: float = _num(3.5, gt=0.0)
    pitch: DoFBenchConfig = field(default_factory=DoFBenchConfig)
    yaw: DoFBenchConfig = field(default_factory=_default_yaw_bench)
    # Cross-coupling and excitation (docs/method.md §10). ``coupling`` C mixes the per-motor
    # play outputs p (rad) before the envelopes: q_d = sum_j C[d][j] p_j, x_d = S_d tanh(g_d
    # q_d / S_d) + offset_d, so pitch's slope from the yaw motor near the centre is
    # g_pitch C[0][1]. The identity (default) leaves every DoF on its own motor.
    coupling: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 0.0), (0.0, 1.0))
    # ``shared``: both motors run the one sweep chain (yaw mirrored; the encoders are fully
    # correlated, so a coupling cannot be identified). ``independent``: pitch motor alone
    # (yaw at rest), then yaw alone (pitch at rest), then both at once with yaw's frequencies
    # times ``joint_frequency_ratio`` and its phase shifted by ``joint_phase_cycles``.
    excitation: Literal["shared", "independent"] = "shared"
    joint_frequency_ratio: float = _num(1.618, gt=0.0)
    joint_phase_cycles: float = 0.25

    def __post_init__(self) -> None:
        super().__post_init__()
        c = self.coupling
        if len(c) != 2 or any(len(row) != 2 for row in c):
            _fail("coupling", f"must be a 2x2 matrix [[pp, py], [yp, yy]], got {c!r}")
        for name in ("amplitudes_rad", "frequencies_hz"):
            values = getattr(self, name)
            if len(values) == 0 or any(
                isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0
                or not math.isfinite(v) for v in values
            ):
                _fail(name, f"must be a non-empty list of positive numbers, got {values!r}")
        if len(self.waveforms) == 0 or any(w not in ("sine", "sawtooth") for w in self.waveforms):
            _fail("waveforms", f"must be a non-empty list of 'sine'/'sawtooth', got "
                               f"{self.waveforms!r}")


@dataclass(frozen=True)
class GMRConfig(_Validated):
    """GMM–GMR plant model fit (docs/method.md §2)."""

    num_components: int = _num(15, ge=1)
    reg_covar: float = _num(1e-6, gt=0.0)
    max_iter: int = _num(500, ge=1)
    n_init: int = _num(3, ge=1)
    seed: int = _num(0, ge=0, lt=SKLEARN_SEED_LIMIT)


@dataclass(frozen=True)
class PlantConfig(_Validated):
    """Simulated plant around the GMR mean (docs/method.md §2).

    ``disturbance="output"``: ``x[k] = m(theta[k]) + load(m(theta[k])) + W[k]`` (the paper).
    ``disturbance="increment"``: ``x[k+1] = x[k] + m(theta[k+1]) - m(theta[k]) + L[k] + W[k]``
    with ``L[k] = load(m(theta[k+1])) - load(m(theta[k]))`` for ``increment_load="difference"``
    (noise integrates, the load stays a bend-dependent distortion) or ``L[k] = load(x[k])``
    for ``increment_load="state"`` (the load pushes every step and accumulates).
    ``load(x) = load_coeff x sin(load_frequency x [rad or deg])``; the noise ``W`` and the camera
    noise come from :class:`NoiseConfig`, the motor range from :class:`ControlLimits`.
    """

    disturbance: Literal["output", "increment"] = "output"
    load_coeff: float = _num(0.03, ge=0.0)
    load_frequency: float = _num(10.0, ge=0.0)
    load_unit: Literal["rad", "deg"] = "rad"
    increment_load: Literal["difference", "state"] = "difference"
    # ``gmr``: the paper's static per-DoF GMR x | theta (I2RISPlant). ``gmr_hysteresis``: a
    # GMR of x given the play-operator states of the motors, with cross-coupling where the
    # data show it (HysteresisPlant, docs/method.md §10).
    model: Literal["gmr", "gmr_hysteresis"] = "gmr"
    # Bench data the plant (and a refitted identifier) is fitted on: ``default`` the shipped
    # bench_data.csv, ``realistic`` the shipped bench_data_realistic.csv (coupled, measured
    # loop widths), ``config`` generated from the run's ``bench`` section. Shipped assets are
    # used when their metadata matches (i2ris_torch/assets/, assets/hysteresis/<bench_data>/).
    bench_data: Literal["default", "realistic", "config"] = "default"


@dataclass(frozen=True)
class RBFConfig(_Validated):
    """RBF identifier structure and initialisation (docs/method.md §3).

    ``init``: ``pretrained`` starts every episode from the least-squares weights fitted on the
    bench data; ``random`` draws the paper's ``w0 ~ N(0, I)`` per episode at ``reset``.
    ``ridge`` is relative: the penalty is ``ridge * trace(A^T A) / N`` for the design ``A``.
    """

    num_basis: int = _num(10, ge=1)
    init: Literal["random", "pretrained"] = "pretrained"
    ridge: float = _num(1e-3, ge=0.0)
    kmeans_seed: int = _num(0, ge=0, lt=SKLEARN_SEED_LIMIT)
    kmeans_n_init: int = _num(10, ge=1)
    # ``coupled``: each DoF's basis is over both DoFs' standardised (x, u) (4-D) instead of its
    # own pair (CoupledRBFModel, docs/method.md §10); the Kalman form H = u_d phi_d is kept.
    coupled: bool = False
    # Weight of the other DoFs' standardised (x, u) in a coupled basis distance (1: isotropic
    # 4-D; smaller: each basis function varies more slowly across the other DoF, which keeps
    # the own-DoF resolution of the N functions; 0.25 measured within 1% of the decoupled
    # one-step error on an uncoupled plant, 1.0 was 8% worse).
    coupled_cross_weight: float = _num(0.25, gt=0.0, le=1.0)


@dataclass(frozen=True)
class KalmanConfig(_Validated):
    """Kalman ("EKF") update of the RBF weights (docs/method.md §4).

    ``preset`` fills whatever is left ``None``: ``paper`` is P0 = I, Q' = 0.07 I, R' = 0.1
    (R' in ratio units (deg/rad)^2, i.e. ``0.1 u^2`` deg^2 in the increment form);
    ``default`` is P0 = I, Q' = 1e-4 I and R from the noise in the measurement,
    ``R = model_error_var + process_coeff (|x| + |x_next|) + 2 camera_var`` [deg^2] for
    the increment ``x_next - x`` (divided by ``u^2`` in the ratio form); ``model_error_var``
    ``None`` takes the value stored with the identifier at pretraining.
    An explicit ``p0``/``process_noise``/``measurement_noise`` (constant R, in the units of
    the chosen measurement form) overrides the preset.
    """

    preset: Literal["paper", "default"] = "default"
    measurement: Literal["increment", "ratio"] = "increment"
    p0: float | None = _num(None, gt=0.0)
    process_noise: float | None = _num(None, ge=0.0)
    measurement_noise: float | None = _num(None, gt=0.0)
    u_eps: float = _num(1e-6, ge=0.0)
    model_error_var: float | None = _num(None, ge=0.0)  # [deg^2]; None: from the asset


@dataclass(frozen=True)
class CostConfig(_Validated):
    """Quadratic tracking cost (docs/method.md §5): Q stage, R control, Q_H terminal."""

    state_weight: float = _num(0.2, ge=0.0)
    control_weight: float = _num(0.6, ge=0.0)
    terminal_weight: float = _num(17.0, ge=0.0)


CompileMode = Literal["auto", "default", "reduce-overhead", "max-autotune-no-cudagraphs"]
"""``torch.compile`` settings of a controller (``control/compiled.py``)."""


@dataclass(frozen=True)
class MPPIConfig(_Validated):
    """MPPI policy (docs/method.md §5). Defaults are the paper preset.

    ``include_nominal`` makes sample 0 the warm-started nominal itself (zero noise), in both
    sampling modes; off in the paper preset (Algorithm 1 samples only the random walk).
    ``compile_mode``: ``auto`` = inductor with its C++ wrapper on CPU (lowest per-call
    overhead), plain inductor on GPU; any other value is passed to ``torch.compile(mode=...)``
    (``reduce-overhead`` = CUDA graphs). ``fast_tanh`` (default on; compiled CPU code only):
    inductor computes ``tanh`` as ``2 / (1 + exp(-2x)) - 1`` instead of its 1-ULP vector
    ``tanh``, for dynamics modules with ``tanh`` units (a user's MLP; the shipped identifier
    has none, so its code is the same either way). Measured (``eval/bench_mppi.py``, a
    ``tanh`` MLP, (1, 4096, 20), one thread): the step 1.6x faster. The absolute error stays
    below ``2e-7`` in float32 (measured 1.8e-7 against 6e-8 for the vector ``tanh``), but the
    result is 0 for ``|x|`` below about ``9e-8``, where ``tanh(x) = x`` (relative error 1):
    ``False`` for a model that needs ``tanh`` of tiny inputs to relative precision
    (docs/method.md §5). ``inline_matvec`` (default on; compiled CPU code only): inductor
    writes a matrix product whose first operand has one row (a user's ``nn.Linear`` in the
    rollout of the returned sequence, which runs one row per episode) as a product and a sum
    fused with the code around it, instead of a GEMM call of a few µs fixed cost; products of
    several rows (the samples' rollout) are left as they are. Measured (``eval/bench_mppi.py
    --matvec-ab``, a ``tanh`` MLP of ``nn.Linear`` layers, (1, 20, 20), one thread): the step
    ~20% faster, with the same ``U`` and ``predicted`` (docs/method.md §5, one-row products).
    The same switch turns on the project's narrow-product pass: a product of several rows with
    at most four output columns (a model's last ``nn.Linear`` onto the state, in the samples'
    rollout) becomes a vectorised sum fused with the code around it instead of a GEMM, equal
    to rounding (docs/method.md §5, narrow products), and so does one with at most four
    summed terms and at most 16,384 outputs (a model's first ``nn.Linear`` on state and
    control: broadcast products fused with its ``tanh``; docs/method.md §5, short products).
    A compiled step with ``num_samples · horizon <= 4096`` first tries its intermediate
    buffers in arrays on the C stack, and where they do not fit inductor's pooled buffers
    (``memory_planning``: one allocation per call instead of one per intermediate buffer);
    the same numbers either way (docs/method.md §5, stack buffers and memory planning).
    A step that runs row-major (``samples_innermost`` resolved to off) compiles with
    inductor's tail vectorisation off: its ``D``-wide state updates as scalar loops instead
    of masked vector loads and stores, 0.85-1.00x the time on an AVX2 EPYC, equal to
    rounding (docs/method.md §5, tail vectorisation).

    Search adaptation (docs/method.md §5 and §11 item 13; every default is off and gives
    the plain step bit for bit):

    - ``noise_adaptation`` (alpha, 0 = off): a per-(episode, DoF) sampling std, reset to
      ``noise_std``, updated after every MPPI iteration to
      ``clip((1 - alpha) sigma + alpha s, noise_std_min, noise_std_max)`` with ``s`` the
      weighted std of the samples' deviations (mean over the horizon) from the new nominal
      (``noise_adaptation_center: new``, CEM) or from the sampling centre (``old``: includes
      the mean shift, as CMA-ES's rank-mu update does, so sigma can grow).
    - ``feedforward``: a sequence that makes the model's rollout hit the previewed targets,
      by ``feedforward_iterations`` Newton steps per horizon step and DoF (central finite
      difference slope) inside the limits; ``nominal`` samples around
      ``U + feedforward_blend (ff - U)`` instead of the warm start ``U``, ``mixture`` samples
      the second half of the ``M`` samples around it (the first half around ``U``),
      ``sample`` makes it the last sample.
    - ``iterations``: MPPI iterations per control step, each sampling around the previous
      one's weighted mean with fresh noise.
    - ``noise_smoothing`` (beta, 0 = white): AR(1) noise along the horizon,
      ``eps_k = beta eps_{k-1} + sqrt(1 - beta^2) n_k`` (same marginal std).

    ``samples_innermost``: the memory layout of the samples handed to the rollout
    (docs/method.md §5). ``always`` stores the ``(B, M, H, D)`` samples with ``M`` contiguous,
    so a model whose per-sample arithmetic is elementwise is vectorised along the samples;
    ``never`` keeps them row-major; ``auto`` (default) does it where the dynamics module
    declares ``samples_innermost = True`` (the shipped RBF identifier does), ``M >= 64``
    (below, the extra transpose costs more than it saves: 5 µs at M = 20) and torch runs on
    one thread (with two, the layout's kernels ran 2.3-2.9x slower at B = 1; checked at
    every call). Values agree to rounding across layouts; the random numbers are the same.

    ``noise_source``: where the step's ``N(0, 1)`` noise comes from (docs/method.md §5).
    ``counter`` (default): the generator draws a key of two 32-bit words per episode and
    step, and the step computes the noise from it in its compiled graph (a keyed integer
    hash of each number's index and Box-Muller, ``control/counter_noise.py``); measured
    (``eval/bench_mppi.py --noise-ab``, (1, 4096, 20), one thread) 1.13x faster for a
    ``tanh`` MLP and 1.29x for the identifier than ``torch``, which draws it with
    ``torch.randn`` before the step (one Mersenne Twister number after the other). Both give
    standard normal noise, but different numbers for the same seed; the shipped experiment
    configs keep ``torch``, with which their documented results were measured. Eagerly
    (``compile=False``) ``counter`` is the slower one: its hash runs as separate kernels
    (1.6-2.5 ms against 0.42 ms for ``torch.randn`` at (1, 4096, 20), docs/method.md §5), so
    an eager controller should set ``torch``.
    """

    num_samples: int = _num(20, ge=1)
    horizon: int = _num(20, ge=1, le=HORIZON_LIMIT)
    temperature: float = _num(0.01, gt=0.0)
    noise_std: float = _num(0.005, gt=0.0)
    sampling: Literal["random_walk", "gaussian"] = "random_walk"
    adaptive_temperature: bool = False
    target_ess_fraction: float = _num(0.1, gt=0.0, le=1.0)
    # Bisection halvings: past the 53 bits of a float64 mantissa they change nothing, and a
    # count of 1e9 never finished.
    temperature_iterations: int = _num(12, ge=1, le=64)
    include_nominal: bool = False
    compile: bool = True
    compile_mode: CompileMode = "auto"
    fast_tanh: bool = True
    inline_matvec: bool = True
    noise_adaptation: float = _num(0.0, ge=0.0, le=1.0)
    noise_adaptation_center: Literal["new", "old"] = "new"
    noise_std_min: float = _num(0.002, gt=0.0)
    noise_std_max: float = _num(0.05, gt=0.0)
    feedforward: Literal["off", "nominal", "mixture", "sample"] = "off"
    feedforward_iterations: int = _num(2, ge=1)
    feedforward_blend: float = _num(1.0, ge=0.0, le=1.0)
    iterations: int = _num(1, ge=1)
    noise_smoothing: float = _num(0.0, ge=0.0, lt=1.0)
    samples_innermost: Literal["auto", "always", "never"] = "auto"
    noise_source: Literal["counter", "torch"] = "counter"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.noise_std_min > self.noise_std_max:
            _fail("noise_std_min", f"must be <= noise_std_max ({self.noise_std_max}), got "
                                   f"{self.noise_std_min}")


@dataclass(frozen=True)
class MPCConfig(_Validated):
    """Gradient-based MPC baseline (docs/method.md §6).

    ``optimizer``: ``lbfgs`` is the batched L-BFGS of ``control/mpc.py`` (every problem its
    own memory, line search and stopping test); ``torch_lbfgs`` is ``torch.optim.LBFGS`` with a
    strong-Wolfe line search on the whole batch as one problem; ``adam`` uses
    ``learning_rate`` (L-BFGS takes the unit quasi-Newton step). ``tolerance_grad`` bounds the
    largest gradient entry per episode; ``tolerance_change`` bounds the step and the relative
    change of the cost (absolute cost change for ``torch_lbfgs``). ``max_step`` caps every
    entry of an ``lbfgs`` step in the optimiser's variable (about ``u / max_increment``; 0: no
    cap): a trust region that keeps the line search from jumping into another basin of the
    identifier's non-convex cost. ``max_iterations`` = 100 lets a warm-started step converge
    (measured: 33 iterations on average, at most 47, on a 50-step closed loop); it bounds each
    pass of a solve with the motor angle (the relaxation, then at most two exact-map solves of
    the rows that leave the motor range, docs/method.md §6), and the reported ``iterations``
    count all passes. ``per_dof``
    optimises every (episode, DoF) as its own problem (the DoFs are decoupled, docs/method.md §1); a
    cost returning one joint ``(B,)`` value, or ``per_dof=False`` for a model that couples
    the DoFs, makes every episode one problem. ``compile`` (default on, as for MPPI) runs the
    solver's graphs through ``torch.compile``: the same numbers to rounding, 20-40x faster per
    step than eager (B = 1, H = 20, ``eval/bench_mpc.py``: 6.6 vs 139 ms on the project's
    2-core VM, 7.5 vs 317 ms on a 2-core AVX2 machine), with an eager
    fallback if compilation fails. The first call of each shape compiles for minutes on a
    small machine; later processes load it from the compile cache (docs/method.md §11);
    ``compile=False`` for a few calls only. ``hold_start`` starts every
    problem (each pass of it) from the cheaper of the shifted warm start and ``u = 0`` (hold
    the motor), which
    frees a solver that the warm start keeps in a spurious minimum at the increment limit.
    ``parallel_line_search`` (``lbfgs`` only) evaluates all trial steps of the line search
    in one batched call and takes the cheapest Armijo point, so that the solve runs as a
    start graph, blocks of ``iterations_per_call`` iterations (one host read each) and a
    finish graph (docs/method.md §6); False is the sequential backtracking search.
    ``iterations_per_call`` = 4: one compiled call and one host read per 4 iterations (a
    stopped row is masked, so the iterates are those of 1 per call up to float32 rounding;
    measured 0.62x IPOPT's time per step against 0.79x at 1, ``eval/bench_mpc.py``).
    ``compile_mode`` and ``fast_tanh`` as in :class:`MPPIConfig` (``auto``: inductor's C++
    wrapper on CPU, every graph first tried with its intermediate buffers on the C stack,
    which fit at B = 1; docs/method.md §5, stack buffers).
    ``trial_gradients`` (parallel line search): ``accepted`` evaluates the trial steps
    forward only and the gradient once, at the accepted point; ``all`` takes value and
    gradient at every trial in one pass. Same iterates up to rounding. ``accepted`` has less
    arithmetic, which bounds a batch (B = 25: 23 vs 41 ms per solve on tuned.yaml), and at
    B = 1 it took 0.69x the time of ``all`` (2.16 vs 3.11 ms, ``eval/bench_mpc.py``).
    ``auto`` (default) is ``accepted`` at every batch size (docs/method.md §6); until every
    graph formed its increments without ``torch.diff`` it was ``all`` for one episode, where
    ``accepted`` was then not bit-reproducible (docs/method.md §11, trap 15).
    """

    horizon: int = _num(20, ge=1, le=HORIZON_LIMIT)
    optimizer: Literal["lbfgs", "torch_lbfgs", "adam"] = "lbfgs"
    max_iterations: int = _num(100, ge=1)
    tolerance_grad: float = _num(1e-7, ge=0.0)
    tolerance_change: float = _num(1e-9, ge=0.0)
    learning_rate: float = _num(0.01, gt=0.0)
    history_size: int = _num(10, ge=1, le=HORIZON_LIMIT)
    max_step: float = _num(0.5, ge=0.0)
    per_dof: bool = True
    compile: bool = True
    hold_start: bool = True
    parallel_line_search: bool = True
    iterations_per_call: int = _num(4, ge=1)
    compile_mode: CompileMode = "auto"
    fast_tanh: bool = True
    trial_gradients: Literal["auto", "accepted", "all"] = "auto"


@dataclass(frozen=True)
class EstimatorConfig(_Validated):
    """Per-DoF scalar Kalman filter on the tip angle (docs/method.md §7)."""

    process_noise_min: float = _num(1e-3, ge=0.0)
    innovation_decay: float = _num(0.95, ge=0.0, lt=1.0)


@dataclass(frozen=True)
class ControllerSpec(_Validated):
    """One controller of an experiment: which kind, what it feeds back, which model.

    ``overrides`` changes fields of the run's ``mppi`` or ``mpc`` section (by ``type``) for
    this controller only, e.g. ``{"num_samples": 1024}``.
    """

    name: str = "mppi"
    type: Literal["mppi", "mpc"] = "mppi"
    feedback: Literal["measurement", "estimate"] = "measurement"
    model: Literal["adaptive", "frozen"] = "adaptive"
    target: Literal["hold", "preview"] = "hold"
    identifier_input: Literal["measurement", "estimate"] = "measurement"
    overrides: Mapping[str, Any] = field(default_factory=dict)


def _default_controllers() -> tuple[ControllerSpec, ...]:
    return (
        ControllerSpec(name="MPPI", type="mppi"),
        ControllerSpec(name="MPC", type="mpc"),
    )


#: What ``experiment.device`` may say: a device type and an optional index (checked again
#: by torch, and for availability, before a run starts: ``experiment.validate_config``).
_DEVICE = re.compile(r"[a-z][a-z0-9_]*(:\d+)?")


@dataclass(frozen=True)
class ExperimentConfig(_Validated):
    """The tracking experiment (docs/method.md §8)."""

    references: tuple[str, ...] = (
        "horizontal_oval",
        "vertical_oval",
        "horizontal_infinity",
        "vertical_infinity",
        "star",
    )
    num_points: int = _num(200, ge=2, le=1_000_000)
    repeats: int = _num(5, ge=1)
    # Evaluation seeds: every seed runs references x repeats with its own random streams.
    seeds: tuple[int, ...] = (0,)
    # The tuning split (docs/method.md §9): settings are chosen on these references and
    # seeds (eval/tune.py) and reported on `references` and `seeds`; tuning seeds must be
    # disjoint from the evaluation seeds. Empty tuning references: the evaluation ones.
    tuning_references: tuple[str, ...] = ()
    tuning_seeds: tuple[int, ...] = (100, 101)
    start: Literal["reference", "zero"] = "reference"
    dropout_rate: float = _num(0.0, ge=0.0, lt=1.0)
    device: str = "cpu"
    dtype: Literal["float32", "float64"] = "float32"
    custom_references: Mapping[str, Any] = field(default_factory=dict)
    # Episodes per (reference, controller) rerun alone (B = 1, one thread) to time a control
    # step as the paper does (docs/method.md §8); 0 skips the timing runs.
    timing_episodes: int = _num(5, ge=0)
    timing_threads: int = _num(1, ge=1)
    # CPU threads of the batched runs (0 keeps torch's default). One by default: on the
    # 2-core VM the compiled controllers' OpenMP kernels ran slower on two threads than on
    # one (MPPI, tuned.yaml: 138 vs 32 ms per step at B = 25, 880 vs 362 ms at B = 256;
    # eval/bench_throughput.py --threads), and timing_threads then needs no switch.
    threads: int = _num(1, ge=0)
    # Control steps per timing episode (its first ones); 0 = the whole episode. Times per
    # step do not depend on the episode length, and a slow baseline then fits a short run.
    timing_steps: int = _num(0, ge=0)
    controllers: tuple[ControllerSpec, ...] = field(default_factory=_default_controllers)
    tensorboard: bool = True
    figures: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("seeds", "tuning_seeds"):
            values = getattr(self, name)
            if any(v < 0 or v >= SEED_LIMIT for v in values):
                _fail(name, f"must be a list of integers in [0, 2**63), got {list(values)!r}")
            if len(set(values)) != len(values):
                _fail(name, f"must not repeat a seed, got {list(values)!r}")
        if not self.seeds:
            _fail("seeds", "must name at least one evaluation seed")
        if not self.references:
            _fail("references", "must name at least one reference")
        if not self.controllers:
            _fail("controllers", "must list at least one controller")
        if not _DEVICE.fullmatch(self.device):
            _fail("device", f"must be a torch device such as 'cpu', 'cuda' or 'cuda:1', got "
                            f"{self.device!r}")
        shared = sorted(set(self.seeds) & set(self.tuning_seeds))
        if shared:
            _fail("tuning_seeds", f"must be disjoint from the evaluation seeds; both hold "
                                  f"{shared}")


@dataclass(frozen=True)
class RunConfig(_Validated):
    """Everything one evaluation run needs."""

    name: str = "run"
    bench: BenchDataConfig = field(default_factory=BenchDataConfig)
    gmr: GMRConfig = field(default_factory=GMRConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    limits: ControlLimits = field(default_factory=ControlLimits)
    plant: PlantConfig = field(default_factory=PlantConfig)
    rbf: RBFConfig = field(default_factory=RBFConfig)
    kalman: KalmanConfig = field(default_factory=KalmanConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    mppi: MPPIConfig = field(default_factory=MPPIConfig)
    mpc: MPCConfig = field(default_factory=MPCConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        # The run folder is named after it (results.make_run_dir): a path would escape --root.
        if not is_plain_name(self.name):
            _fail("name", f"must be a plain name for the run folder (no '/', '\\' or NUL, "
                          f"not dots only), got {self.name!r}")
        if self.experiment.dtype == "float32":
            for key, value in _numbers(self):
                _check_float32(key, value)
            # Overrides hold the YAML's values (``1e-9`` is a string there): check them as
            # the controller will read them.
            for i, spec in enumerate(self.experiment.controllers):
                prefix = f"experiment.controllers[{i}].overrides"
                built = _build(MPPIConfig if spec.type == "mppi" else MPCConfig,
                               spec.overrides, prefix)
                for key, value in _numbers(built, prefix):
                    if key[len(prefix) + 1:].split(".")[0] in spec.overrides:
                        _check_float32(key, value)


#: The float32 range: a setting outside it becomes inf or 0 in a float32 run, and the run
#: then fails far from the setting (seen: ``limits.max_increment=1e300`` as an overflow in
#: the controls' clamp, ``mppi.temperature=1e-300`` as "u must be finite").
_F32_MAX = 3.4028234663852886e38
_F32_TINY = 1.1754943508222875e-38


def _numbers(obj: Any, prefix: str = "") -> list[tuple[str, float]]:
    """Every float setting of a config tree (controller overrides included), dotted keys."""
    out: list[tuple[str, float]] = []
    if dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            out += _numbers(getattr(obj, f.name), f"{prefix}.{f.name}" if prefix else f.name)
    elif isinstance(obj, Mapping):
        for k, v in obj.items():
            out += _numbers(v, f"{prefix}.{k}")
    elif isinstance(obj, (tuple, list)):
        for i, v in enumerate(obj):
            out += _numbers(v, f"{prefix}[{i}]")
    elif isinstance(obj, float):
        out.append((prefix, obj))
    return out


def _check_float32(key: str, value: float) -> None:
    if abs(value) > _F32_MAX:
        _fail(key, f"{value!r} is too large for a float32 run (|value| <= 3.4e38; "
                   "or set experiment.dtype: float64)")
    if value != 0.0 and abs(value) < _F32_TINY:
        _fail(key, f"{value!r} is too small for a float32 run (0 or |value| >= 1.2e-38; "
                   "or set experiment.dtype: float64)")


# --------------------------------------------------------------------------------------------
# Loader
# --------------------------------------------------------------------------------------------


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate mapping keys instead of keeping the last one."""


def _construct_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False):
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if not isinstance(key, (str, int, float, bool)) and key is not None:
            line = key_node.start_mark.line + 1
            raise ConfigError(f"a key must be a name, not a {type(key).__name__} "
                              f"(line {line})")
        if key in seen:
            line = key_node.start_mark.line + 1
            raise ConfigError(f"duplicate key (line {line})", key=str(key))
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping
)


def _build(cls: type, data: Mapping[str, Any], prefix: str = "") -> Any:
    """Build dataclass ``cls`` from ``data``, reporting problems by full dotted key."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        dotted = f"{prefix}.{key}" if prefix else str(key)
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1, cutoff=0.5)
            full = (prefix + "." if prefix else "") + close[0] if close else ""
            hint = f"; did you mean {full!r}?" if close else ""
            raise ConfigError(f"unknown key{hint}", key=dotted)
        kwargs[key] = _convert(dotted, value, hints[key], fields[key].metadata, coerce=True)
    try:
        obj = cls(**kwargs)
    except ConfigError as err:
        # Cross-field checks name their field; give it the full dotted prefix.
        if err.key is None or not prefix or err.key.startswith(prefix + "."):
            raise
        raise ConfigError(err.detail, key=f"{prefix}.{err.key}") from None
    if cls is ControllerSpec:
        _check_controller(obj, prefix)
    if cls is ExperimentConfig:
        _check_controller_names(obj, prefix)
    return obj


def _check_controller_names(exp: ExperimentConfig, prefix: str) -> None:
    # results.csv, the report and --resume key every episode by controller name.
    first: dict[str, int] = {}
    for i, spec in enumerate(exp.controllers):
        # An empty name left results.csv's controller column blank, and a '/' splits the
        # TensorBoard tags track/<controller>/... into more levels.
        if not is_plain_name(spec.name):
            raise ConfigError(f"must be a plain, non-empty name (no '/', '\\' or NUL, not "
                              f"dots only), got {spec.name!r}",
                              key=f"{prefix}.controllers[{i}].name")
        if spec.name in first:
            raise ConfigError(
                f"duplicate controller name {spec.name!r} (also in "
                f"controllers[{first[spec.name]}]); results are keyed by name",
                key=f"{prefix}.controllers[{i}].name",
            )
        first[spec.name] = i


def _check_controller(spec: ControllerSpec, prefix: str) -> None:
    target = MPPIConfig if spec.type == "mppi" else MPCConfig
    _build(target, spec.overrides, f"{prefix}.overrides")


def from_dict(data: Mapping[str, Any], cls: type = RunConfig) -> Any:
    """Build a config dataclass from a plain mapping (as read from YAML)."""
    return _build(cls, data)


def _parse_override(item: str) -> tuple[list[str], Any]:
    if "=" not in item:
        raise ConfigError(f"override {item!r} must look like key=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"override {item!r} has an empty key")
    try:
        value = yaml.load(raw, Loader=_UniqueKeyLoader) if raw.strip() else None
    except ConfigError as err:
        raise ConfigError(f"cannot parse value {raw!r}: {err.detail}", key=key) from None
    except yaml.YAMLError as err:
        # One line, as for a file (str(err) spans several, with a caret under the column).
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise ConfigError(f"cannot parse value {raw!r}: {problem}", key=key) from None
    return key.split("."), value


def _set_dotted(data: dict[str, Any], parts: list[str], value: Any) -> None:
    node = data
    for p in parts[:-1]:
        nxt = node.get(p)
        if not isinstance(nxt, dict):
            nxt = {}
            node[p] = nxt
        node = nxt
    node[parts[-1]] = value


def load_config(
    path: str | Path | None = None, overrides: Sequence[str] = ()
) -> RunConfig:
    """Read a YAML run config and apply dotted ``key=value`` overrides.

    Args:
        path: YAML file; ``None`` starts from the defaults.
        overrides: e.g. ``("mppi.num_samples=64", "experiment.repeats=2")``.

    Raises:
        ConfigError: one error naming the file and the full dotted key.
    """
    if path is not None and not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"load_config: path must be a str or Path (or None), got "
                        f"{type(path).__name__}")
    if isinstance(overrides, (str, bytes)) or not isinstance(overrides, Iterable):
        # A bare "key=value" string was read character by character.
        hint = " (wrap it in a list)" if isinstance(overrides, str) else ""
        raise TypeError("load_config: overrides must be a list of 'key=value' strings, got "
                        f"{type(overrides).__name__}{hint}")
    kind = type(overrides).__name__
    overrides = list(overrides)  # a generator is read once, here
    bad = [type(o).__name__ for o in overrides if not isinstance(o, str)]
    if bad:
        raise TypeError("load_config: overrides must be a list of 'key=value' strings, got "
                        f"{kind} holding {bad[0]}")
    spath = None if path is None else str(path)
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError("file not found", path=spath)
        try:
            text = p.read_text()
        except (OSError, UnicodeDecodeError) as err:
            raise ConfigError(f"cannot read file: {err}", path=spath) from None
        try:
            loaded = yaml.load(text, Loader=_UniqueKeyLoader)
        except ConfigError as err:
            raise ConfigError(err.detail, key=err.key, path=spath) from None
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            where = f" at line {mark.line + 1}" if mark is not None else ""
            problem = getattr(err, "problem", None) or str(err).splitlines()[0]
            raise ConfigError(f"YAML syntax error{where}: {problem}", path=spath) from None
        if loaded is None:
            raise ConfigError("file is empty", path=spath)
        if not isinstance(loaded, dict):
            raise ConfigError(
                f"top level must be a mapping, got {type(loaded).__name__}", path=spath
            )
        data = loaded
    for item in overrides:
        parts, value = _parse_override(item)
        _set_dotted(data, parts, value)
    try:
        return _build(RunConfig, data)
    except ConfigError as err:
        raise ConfigError(err.detail, key=err.key, path=spath) from None


def config_to_dict(cfg: Any) -> Any:
    """Plain-Python (YAML-serialisable) view of a config dataclass."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: config_to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (tuple, list)):
        return [config_to_dict(v) for v in cfg]
    if isinstance(cfg, Mapping):
        return {str(k): config_to_dict(v) for k, v in cfg.items()}
    return cfg


def dump_config(cfg: Any) -> str:
    """YAML text of a config that :func:`load_config` reads back to an equal config."""
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False)
