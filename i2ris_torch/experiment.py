"""RunConfig -> objects -> closed loops -> run folder (what ``eval/run.py`` calls), SPEC §8.

A run folder holds ``config.yaml`` (the resolved config), TensorBoard event files,
``results.csv`` (one row per episode, written as each controller's batch of episodes
finishes), ``results.md`` (the paper's Table I layout) and ``fig4.png``.

For every controller all references × repeats run as one batch; the disturbance
realisation of an episode depends only on (seed, batch layout), so every controller meets
the same noise (common random numbers, which makes the paired tests meaningful). The time
per control step is then measured as the paper does: one episode at a time (B = 1) on
``timing_threads`` CPU threads; batched throughput is reported beside it.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import datetime as _dt
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .config import (
    ControllerSpec,
    GMRConfig,
    MPCConfig,
    MPPIConfig,
    RBFConfig,
    RunConfig,
    config_to_dict,
    dump_config,
)
from .control.base import Controller
from .control.cost import QuadraticCost
from .estimation.state import TipAngleEstimator
from .logging import Logger, NullLogger, TensorBoardLogger
from .metrics import mean_std, timing_summary
from .sim import SimResult, simulate
from .trajectories import resolve_references

__all__ = [
    "RunInterrupted",
    "ExperimentResult",
    "build_plant",
    "build_identifier",
    "build_controller",
    "make_run_dir",
    "run_experiment",
    "CSV_COLUMNS",
    "check_resume",
    "read_results_csv",
    "validate_config",
]

DOFS = ("pitch", "yaw")

CSV_COLUMNS = (
    "controller",
    "reference",
    "repeat",
    "seed",
    "rmse_pitch",
    "rmse_yaw",
    "rmse_meas_pitch",
    "rmse_meas_yaw",
    "floor_pitch",
    "floor_yaw",
    "ratio_pitch",
    "ratio_yaw",
    "ess_mean",
    "ident_err_pitch",
    "ident_err_yaw",
    "dropped",
    "skipped_updates",
    "ms_per_step",
    "batched_us_per_episode_step",
)
TIMING_COLUMNS = ("ms_per_step", "batched_us_per_episode_step")


class RunInterrupted(Exception):
    """The run was interrupted; the run folder holds every finished controller's results."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        super().__init__(f"run interrupted; partial results kept in {run_dir}")


@dataclass
class ExperimentResult:
    """What a run produced."""

    run_dir: Path
    rows: list[dict[str, Any]] = field(default_factory=list)
    sims: dict[str, SimResult] = field(default_factory=dict)
    table: str = ""
    interrupted: bool = False


# --------------------------------------------------------------------------------------------
# Building the objects
# --------------------------------------------------------------------------------------------


def build_plant(cfg: RunConfig) -> nn.Module:
    """The GMR plant: the shipped fit when the GMR settings are the shipped ones, else a fit
    on the shipped bench data with ``cfg.gmr`` (the plant always runs in float64)."""
    from .models.plant import I2RISPlant

    if cfg.gmr == GMRConfig():
        plant = I2RISPlant.pretrained(cfg.plant)
    else:
        plant = I2RISPlant.fit(cfg.gmr, cfg.plant)
    return plant.double()


def build_identifier(cfg: RunConfig) -> nn.Module:
    """The RBF identifier: the shipped centres/weights when ``cfg.rbf`` matches them, else
    fitted on the shipped bench data with ``cfg.rbf`` (e.g. more basis functions)."""
    from .data import load_bench_data
    from .models.rbf import RBFIdentifier

    # The shipped asset was fitted with the default structure; init only changes reset().
    if dataclasses.replace(cfg.rbf, init=RBFConfig().init) == RBFConfig():
        return RBFIdentifier.pretrained(kalman=cfg.kalman, rbf=cfg.rbf)
    x, u, x_next = load_bench_data().transitions()
    return RBFIdentifier.from_data(x, u, x_next, cfg.rbf, cfg.kalman)


def _with_overrides(base: Any, overrides: dict[str, Any]) -> Any:
    if not overrides:
        return base
    data = config_to_dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    from .config import from_dict

    return from_dict(data, type(base))


def build_controller(spec: ControllerSpec, cfg: RunConfig, model: nn.Module) -> Controller:
    """MPPI or GradientMPC on ``model`` with the run's cost and the spec's overrides."""
    cost = QuadraticCost.from_config(cfg.cost)
    if spec.type == "mppi":
        from .control.mppi import MPPI

        mcfg: MPPIConfig = _with_overrides(cfg.mppi, dict(spec.overrides))
        return MPPI(model, mcfg, cost)
    from .control.mpc import GradientMPC

    ccfg: MPCConfig = _with_overrides(cfg.mpc, dict(spec.overrides))
    return GradientMPC(model, ccfg, cost)


def make_run_dir(root: str | Path, name: str, out: str | Path | None = None) -> Path:
    """A new run folder: ``out`` (must not exist or be empty) or ``root/name-<time>[-n]``."""
    if out is not None:
        p = Path(out)
        if p.exists() and (not p.is_dir() or any(p.iterdir())):
            raise ValueError(f"--out {p}: folder exists and is not empty; choose a new one")
        p.mkdir(parents=True, exist_ok=True)
        return p
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{name}-{stamp}"
    p, n = base, 1
    while p.exists():
        p = base.with_name(f"{base.name}-{n}")
        n += 1
    p.mkdir(parents=True)
    return p


# --------------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------------


@dataclass
class _Setup:
    plant: nn.Module
    identifier: nn.Module
    references: dict[str, np.ndarray]
    theta0: dict[str, torch.Tensor]
    dtype: torch.dtype
    device: torch.device


def _prepare(cfg: RunConfig) -> _Setup:
    exp = cfg.experiment
    device = torch.device(exp.device)
    dtype = torch.float64 if exp.dtype == "float64" else torch.float32
    plant = build_plant(cfg).to(device)
    identifier = build_identifier(cfg).to(device=device, dtype=dtype)
    refs = resolve_references(exp.references, exp.num_points, exp.custom_references)
    theta0: dict[str, torch.Tensor] = {}
    for name, pts in refs.items():
        if exp.start == "reference":
            x0 = torch.as_tensor(pts[:1], dtype=torch.float64, device=device)
            theta0[name] = plant.motor_angle_for(x0)  # (1, D)
        else:
            theta0[name] = torch.zeros(1, 2, dtype=torch.float64, device=device)
    return _Setup(plant, identifier, refs, theta0, dtype, device)


def _generators(seed: int, device: torch.device) -> dict[str, torch.Generator]:
    def g(offset: int) -> torch.Generator:
        return torch.Generator(device=device).manual_seed(seed * 1000 + offset)

    return {
        "plant_generator": g(1),
        "control_generator": g(2),
        "identifier_generator": g(3),
        "dropout_generator": g(4),
    }


@dataclass
class _Parts:
    """A controller with its model (and estimator), built once per controller spec and reused
    for every episode batch, so that compiled graphs are built once per batch shape."""

    identifier: nn.Module
    controller: Controller
    estimator: TipAngleEstimator | None
    adaptive: bool


def _build_parts(spec: ControllerSpec, cfg: RunConfig, setup: _Setup) -> _Parts:
    ident = copy.deepcopy(setup.identifier)
    ctrl = build_controller(spec, cfg, ident).to(setup.device)
    estimator = None
    if spec.feedback == "estimate" or spec.identifier_input == "estimate":
        estimator = TipAngleEstimator(ident, cfg.estimator).to(setup.device)
    return _Parts(ident, ctrl, estimator, spec.model != "frozen")


def _loop(
    spec: ControllerSpec,
    cfg: RunConfig,
    setup: _Setup,
    reference: torch.Tensor,
    theta0: torch.Tensor,
    seed: int,
    on_step: Callable[[int], None] | None,
    parts: _Parts | None = None,
) -> SimResult:
    """One batched closed loop of controller ``spec`` over ``reference (B, T, D)``."""
    parts = parts if parts is not None else _build_parts(spec, cfg, setup)
    if not parts.adaptive:
        # Non-adaptive: the identifier frozen at its prior weights (never updated).
        parts.identifier.reset(reference.shape[0], generator=_generators(seed, setup.device)[
            "identifier_generator"])
    return simulate(
        setup.plant,
        parts.controller,
        reference,
        identifier=parts.identifier if parts.adaptive else None,
        estimator=parts.estimator,
        target=spec.target,
        feedback=spec.feedback,
        identifier_input=spec.identifier_input,
        theta0=theta0,
        dropout_rate=cfg.experiment.dropout_rate,
        on_step=on_step,
        **_generators(seed, setup.device),
    )


def _nan_mean(t: torch.Tensor) -> float:
    v = t[torch.isfinite(t)]
    return float(v.mean()) if v.numel() else float("nan")


def _rows_for(
    spec: ControllerSpec,
    sim: SimResult,
    layout: list[tuple[str, int]],
    seed: int,
    batched_us: float,
) -> list[dict[str, Any]]:
    rows = []
    rm, rmz, fl = sim.rmse.cpu(), sim.rmse_measured.cpu(), sim.noise_floor.cpu()
    ierr = torch.sqrt(
        torch.nanmean(sim.identifier_error.cpu().double().square(), dim=1)
    )  # (B, D)
    for b, (ref, rep) in enumerate(layout):
        row: dict[str, Any] = {
            "controller": spec.name,
            "reference": ref,
            "repeat": rep,
            "seed": seed,
        }
        for d, dof in enumerate(DOFS):
            row[f"rmse_{dof}"] = float(rm[b, d])
            row[f"rmse_meas_{dof}"] = float(rmz[b, d])
            row[f"floor_{dof}"] = float(fl[b, d])
            row[f"ratio_{dof}"] = float(rm[b, d] / fl[b, d]) if fl[b, d] > 0 else float("nan")
            row[f"ident_err_{dof}"] = float(ierr[b, d])
        row["ess_mean"] = _nan_mean(sim.ess[b].cpu())
        row["dropped"] = int(sim.dropped[b].sum())
        row["skipped_updates"] = int(sim.skipped_updates[b].sum())
        row["ms_per_step"] = float("nan")
        row["batched_us_per_episode_step"] = batched_us
        rows.append(row)
    return rows


def _time_episodes(
    spec: ControllerSpec, cfg: RunConfig, setup: _Setup, seed: int, parts: _Parts
) -> dict[tuple[str, int], float]:
    """Median ms per control step of single episodes (B = 1), as the paper times them.

    The caller sets the thread count (``timing_threads``) once for all timing runs.
    """
    exp = cfg.experiment
    out: dict[tuple[str, int], float] = {}
    for i, (name, pts) in enumerate(setup.references.items()):
        ref = torch.as_tensor(pts, dtype=setup.dtype, device=setup.device).unsqueeze(0)
        if exp.timing_steps > 0:
            ref = ref[:, : exp.timing_steps + 1]
        for rep in range(min(exp.timing_episodes, exp.repeats)):
            sim = _loop(
                spec, cfg, setup, ref, setup.theta0[name], seed + 7919 * (1 + i + rep), None,
                parts,
            )
            # Skip the first steps: they include one-time compilation and warm-up.
            times = sim.solve_time[min(5, sim.solve_time.numel() - 1):]
            out[(name, rep)] = timing_summary(times.numpy())["median_ms"]
    return out


def _write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(CSV_COLUMNS))
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r[k]) for k in CSV_COLUMNS})
    tmp.replace(path)


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return v


def _log_episodes(
    logger: Logger, spec: ControllerSpec, sim: SimResult, layout: list[tuple[str, int]],
    reference: torch.Tensor,
) -> None:
    state, meas, theta = sim.state.cpu(), sim.measurement.cpu(), sim.theta.cpu()
    ref = reference.cpu()
    for b, (name, rep) in enumerate(layout):
        base = f"track/{spec.name}/{name}/rep{rep}"
        for k in range(state.shape[1]):
            vals = {}
            for d, dof in enumerate(DOFS):
                vals[f"{base}/{dof}/reference"] = ref[b, k + 1, d]
                vals[f"{base}/{dof}/state"] = state[b, k, d]
                m = meas[b, k, d]
                if torch.isfinite(m):
                    vals[f"{base}/{dof}/measured"] = m
                vals[f"{base}/{dof}/commanded"] = theta[b, k, d]
            logger.scalars(vals, k + 1)
    ess = sim.ess.cpu()
    ierr = sim.identifier_error.cpu().abs()
    names = sorted({n for n, _ in layout})
    for name in names:
        idx = [b for b, (n, _) in enumerate(layout) if n == name]
        for k in range(state.shape[1]):
            vals = {f"metrics/{spec.name}/{name}/solve_ms": float(sim.solve_time[k]) * 1e3}
            e = ess[idx, k]
            if torch.isfinite(e).any():
                vals[f"metrics/{spec.name}/{name}/ess"] = _nan_mean(e)
            ie = ierr[idx, k]
            if torch.isfinite(ie).any():
                vals[f"metrics/{spec.name}/{name}/identifier_abs_error"] = _nan_mean(ie)
            logger.scalars(vals, k + 1)


def run_experiment(
    cfg: RunConfig,
    run_dir: str | Path,
    *,
    logger: Logger | None = None,
    progress: Callable[[int], None] | None = None,
    resume: bool = False,
) -> ExperimentResult:
    """Run every controller of ``cfg.experiment`` and write the run folder.

    Args:
        cfg: the resolved run config.
        run_dir: an existing (empty) folder, see :func:`make_run_dir`; with ``resume`` an
            earlier run folder of the same config (see :func:`check_resume`).
        logger: where TensorBoard data goes; default a TensorBoard logger in ``run_dir``
            when ``cfg.experiment.tensorboard`` is on, else nothing.
        progress: called with the number of control steps just finished.
        resume: keep the rows of every controller whose episodes are all in ``results.csv``
            and run only the others (results equal a run from scratch: each controller's
            random streams depend only on the seed). ``fig4.png`` is drawn only when every
            controller ran in this call.

    Raises:
        ConfigError: ``resume`` and the folder's ``config.yaml`` differs from ``cfg``.
        RunInterrupted: on KeyboardInterrupt, after writing every finished result.
    """
    from .report import fig4, results_markdown

    run_dir = Path(run_dir)
    exp = cfg.experiment
    previous: list[dict[str, Any]] = []
    if resume:
        previous = check_resume(cfg, run_dir)
    else:
        (run_dir / "config.yaml").write_text(dump_config(cfg))
    if logger is None:
        logger = TensorBoardLogger(run_dir) if exp.tensorboard else NullLogger()
    result = ExperimentResult(run_dir)
    csv_path = run_dir / "results.csv"
    try:
        setup = _prepare(cfg)
        names = list(setup.references)
        layout = [(n, r) for n in names for r in range(exp.repeats)]
        T = {len(p) for p in setup.references.values()}
        if len(T) != 1:
            raise ValueError(
                f"experiment.references: all references of a run need the same number of "
                f"points, got {sorted(T)}"
            )
        reference = torch.stack(
            [torch.as_tensor(setup.references[n], dtype=setup.dtype) for n, _ in layout]
        ).to(setup.device)  # (B, T, D)
        theta0 = torch.cat([setup.theta0[n] for n, _ in layout])  # (B, D)
        tick = (lambda _k: progress(1)) if progress is not None else None
        todo: list[tuple[ControllerSpec, _Parts, list[dict[str, Any]]]] = []
        for spec in exp.controllers:
            kept = _complete_rows(previous, spec.name, layout, exp)
            if kept is not None:
                # Resumed run: this controller's episodes all finished before; keep them.
                result.rows.extend(kept)
                if progress is not None:
                    progress(reference.shape[1] - 1)
                continue
            parts = _build_parts(spec, cfg, setup)
            sim = _loop(spec, cfg, setup, reference, theta0, exp.seed, tick, parts)
            steps = sim.solve_time.numel()
            batched_us = float(sim.solve_time[min(5, steps - 1):].median()) * 1e6 / len(layout)
            rows = _rows_for(spec, sim, layout, exp.seed, batched_us)
            # results.csv grows as each controller's batch finishes.
            result.rows.extend(rows)
            result.sims[spec.name] = sim
            _write_csv(csv_path, result.rows)
            _log_episodes(logger, spec, sim, layout, reference)
            logger.flush()
            todo.append((spec, parts, rows))
        # Timing runs last and on timing_threads threads, set once: switching the thread
        # count back and forth slows small ops down for the rest of the process (PITFALLS).
        if exp.timing_episodes > 0 and todo:
            threads = torch.get_num_threads()
            if threads != exp.timing_threads:
                torch.set_num_threads(exp.timing_threads)
            try:
                for spec, parts, rows in todo:
                    timing = _time_episodes(spec, cfg, setup, exp.seed, parts)
                    for row in rows:
                        key = (row["reference"], row["repeat"])
                        row["ms_per_step"] = timing.get(key, float("nan"))
                    _write_csv(csv_path, result.rows)
            finally:
                if torch.get_num_threads() != threads:
                    torch.set_num_threads(threads)
    except KeyboardInterrupt:
        result.interrupted = True
    finally:
        if result.rows:
            _write_csv(csv_path, result.rows)
    result.table = results_markdown(cfg, result.rows, interrupted=result.interrupted)
    (run_dir / "results.md").write_text(result.table)
    all_ran = len(result.sims) == len(exp.controllers)
    if result.sims and all_ran and exp.figures and not result.interrupted:
        fig = fig4(setup.references, result.sims, layout)
        fig.savefig(run_dir / "fig4.png", dpi=120, bbox_inches="tight")
        logger.figure("figures/fig4", fig)
        import matplotlib.pyplot as plt

        plt.close(fig)
    if result.rows and not result.interrupted:
        logger.hparams(_hparams(cfg), _final_metrics(result.rows))
    logger.flush()
    logger.close()
    if result.interrupted:
        raise RunInterrupted(run_dir)
    return result


def _first_difference(a: Any, b: Any, prefix: str = "") -> str | None:
    """Dotted key of the first difference between two ``config_to_dict`` views."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in list(a) + [k for k in b if k not in a]:
            sub = f"{prefix}.{key}" if prefix else str(key)
            if key not in a or key not in b:
                return sub
            found = _first_difference(a[key], b[key], sub)
            if found is not None:
                return found
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            found = _first_difference(x, y, f"{prefix}[{i}]")
            if found is not None:
                return found
        return None
    return None if a == b else (prefix or "(top level)")


_INT_COLUMNS = ("repeat", "seed", "dropped", "skipped_updates")
_STR_COLUMNS = ("controller", "reference")


def read_results_csv(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a ``results.csv`` with their types back (``nan`` for missing numbers).

    Raises:
        ValueError: the file is not a results table of this version (names the file).
    """
    path = Path(path)
    try:
        with path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames is None:
                return []
            if tuple(reader.fieldnames) != CSV_COLUMNS:
                raise ValueError(f"{path}: columns {reader.fieldnames} are not {list(CSV_COLUMNS)}")
            rows = []
            for line, raw in enumerate(reader, start=2):
                row: dict[str, Any] = {}
                for key in CSV_COLUMNS:
                    value = raw[key]
                    if value is None:
                        raise ValueError(f"{path}: line {line} is truncated")
                    if key in _STR_COLUMNS:
                        row[key] = value
                    elif key in _INT_COLUMNS:
                        row[key] = int(value)
                    else:
                        row[key] = float(value)
                rows.append(row)
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise ValueError(f"{path}: cannot read results ({err})") from None
    except ValueError as err:
        if str(err).startswith(str(path)):
            raise
        raise ValueError(f"{path}: bad value in results ({err})") from None
    return rows


def validate_config(cfg: RunConfig, path: str | Path | None = None) -> None:
    """Checks the YAML loader cannot make alone: every reference resolves (built-in name,
    custom key or CSV file) and all have one length. Cheap: call before making a run folder.

    Raises:
        ConfigError: naming ``path`` (the config file, if given) and ``experiment.references``.
    """
    from .config import ConfigError

    exp = cfg.experiment
    where = None if path is None else str(path)
    try:
        refs = resolve_references(exp.references, exp.num_points, exp.custom_references)
    except (ValueError, OSError) as err:
        raise ConfigError(str(err), key="experiment.references", path=where) from None
    lengths = {len(p) for p in refs.values()}
    if len(lengths) > 1:
        raise ConfigError(f"all references of a run need the same number of points, got "
                          f"{sorted(lengths)}", key="experiment.references", path=where)


def check_resume(cfg: RunConfig, run_dir: str | Path) -> list[dict[str, Any]]:
    """Check that ``run_dir`` is a run folder of exactly ``cfg``; return its finished rows.

    Raises:
        ConfigError: no ``config.yaml`` there, or it differs from ``cfg`` (names the first
            differing key).
        ValueError: ``run_dir`` is not a folder, or its ``results.csv`` is unreadable.
    """
    from .config import ConfigError, load_config

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"--resume {run_dir}: not a run folder")
    saved_path = run_dir / "config.yaml"
    if not saved_path.is_file():
        raise ConfigError("no config.yaml: not a run folder, cannot resume", path=str(saved_path))
    saved = load_config(saved_path)
    if saved != cfg:
        key = _first_difference(config_to_dict(saved), config_to_dict(cfg))
        raise ConfigError(
            "differs from the resolved config; resume needs the same config and overrides "
            "(or start a new run folder)", key=key, path=str(saved_path),
        )
    csv_path = run_dir / "results.csv"
    return read_results_csv(csv_path) if csv_path.is_file() else []


def _complete_rows(
    previous: Sequence[dict[str, Any]], name: str, layout: list[tuple[str, int]], exp: Any
) -> list[dict[str, Any]] | None:
    """The earlier rows of controller ``name`` if they hold every episode of ``layout``
    (and their timing when timing runs are on), in layout order; else ``None``."""
    by_key = {(r["reference"], r["repeat"]): r for r in previous
              if r["controller"] == name and r["seed"] == exp.seed}
    if any(k not in by_key for k in layout):
        return None
    rows = [by_key[k] for k in layout]
    timed = min(exp.timing_episodes, exp.repeats)
    if any(r["repeat"] < timed and not math.isfinite(r["ms_per_step"]) for r in rows):
        return None  # interrupted during its timing runs: run it again
    return rows


def _hparams(cfg: RunConfig) -> dict[str, Any]:
    flat: dict[str, Any] = {}

    def walk(prefix: str, obj: Any) -> None:
        if dataclasses.is_dataclass(obj):
            for f in dataclasses.fields(obj):
                walk(f"{prefix}{f.name}.", getattr(obj, f.name))
        elif isinstance(obj, (bool, int, float, str)):
            flat[prefix[:-1]] = obj

    for section in ("mppi", "mpc", "kalman", "rbf", "plant", "cost"):
        walk(f"{section}.", getattr(cfg, section))
    flat["experiment.controllers"] = ",".join(s.name for s in cfg.experiment.controllers)
    return flat


def _final_metrics(rows: Sequence[dict[str, Any]]) -> dict[str, float]:
    out: dict[str, float] = {}
    for ctrl in sorted({r["controller"] for r in rows}):
        sel = [r for r in rows if r["controller"] == ctrl]
        for dof in DOFS:
            out[f"hparam/{ctrl}/ratio_{dof}"] = mean_std([r[f"ratio_{dof}"] for r in sel]).mean
        out[f"hparam/{ctrl}/ms_per_step"] = mean_std([r["ms_per_step"] for r in sel]).mean
    return out
