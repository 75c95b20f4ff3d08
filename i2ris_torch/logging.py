"""Injected logging: library code returns metrics, a :class:`Logger` writes them.

The TensorBoard tag layout lives here and only here. Tags are namespaced
``<section>/<controller>/<reference>/...`` so that TensorBoard groups them by section:

- ``track/<controller>/<reference>/rep<r>/<dof>/{reference,state,measured,commanded}`` per
  control step (the tracking curves of paper Fig. 4);
- ``metrics/<controller>/<reference>/{solve_ms,ess,identifier_abs_error}`` per step, averaged
  over the repeats;
- ``figures/fig4`` and the run's hyperparameters with ``hparam/<controller>/...`` metrics.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from .types import DOF_NAMES

if TYPE_CHECKING:
    import torch

    from .config import RunConfig
    from .sim import SimResult

__all__ = [
    "Logger",
    "NullLogger",
    "TensorBoardLogger",
    "log_episodes",
    "run_hparams",
    "final_metrics",
]


class Logger(Protocol):
    """What the experiment needs from a logger."""

    def scalar(self, tag: str, value: float, step: int) -> None:
        """One scalar at ``step``."""
        ...

    def scalars(self, tag_values: Mapping[str, Any], step: int) -> None:
        """Several tagged scalars at ``step``."""
        ...

    def figure(self, tag: str, figure: Any, step: int = 0) -> None:
        """A matplotlib figure."""
        ...

    def hparams(self, hparams: Mapping[str, Any], metrics: Mapping[str, float]) -> None:
        """The run's hyperparameters and final metrics."""
        ...

    def flush(self) -> None:
        """Write what is buffered."""
        ...

    def close(self) -> None:
        """Release the writer."""
        ...


class NullLogger:
    """Discards everything."""

    def scalar(self, tag: str, value: float, step: int) -> None:
        """One scalar at ``step``."""
        return None

    def scalars(self, tag_values: Mapping[str, Any], step: int) -> None:
        """Several tagged scalars at ``step``."""
        return None

    def figure(self, tag: str, figure: Any, step: int = 0) -> None:
        """A matplotlib figure."""
        return None

    def hparams(self, hparams: Mapping[str, Any], metrics: Mapping[str, float]) -> None:
        """The run's hyperparameters and final metrics."""
        return None

    def flush(self) -> None:
        """Write what is buffered."""
        return None

    def close(self) -> None:
        """Release the writer."""
        return None


def _hparam_value(v: Any) -> Any:
    if isinstance(v, (bool, int, float, str)):
        return v
    return str(v)


class TensorBoardLogger:
    """Writes TensorBoard event files under ``log_dir``."""

    def __init__(self, log_dir: str | Path) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.log_dir = Path(log_dir)
        self._writer = SummaryWriter(log_dir=str(self.log_dir))

    def scalar(self, tag: str, value: float, step: int) -> None:
        """One scalar at ``step``."""
        self._writer.add_scalar(tag, float(value), global_step=step)

    def scalars(self, tag_values: Mapping[str, Any], step: int) -> None:
        """Several tagged scalars at ``step``, written as one event.

        ``add_scalar`` writes one event per value (about 90 µs each here: the tracking curves
        of one tuned.yaml batch took 7 s); one summary holding every value of the step is
        the same data to TensorBoard (``simple_value`` entries, as ``add_scalar`` writes)."""
        from tensorboard.compat.proto.summary_pb2 import Summary

        summary = Summary(value=[Summary.Value(tag=tag, simple_value=float(value))
                                 for tag, value in tag_values.items()])
        self._writer._get_file_writer().add_summary(summary, global_step=step)

    def figure(self, tag: str, figure: Any, step: int = 0) -> None:
        """A matplotlib figure."""
        self._writer.add_figure(tag, figure, global_step=step, close=False)

    def hparams(self, hparams: Mapping[str, Any], metrics: Mapping[str, float]) -> None:
        """The run's hyperparameters and final metrics."""
        clean = {k: _hparam_value(v) for k, v in hparams.items()}
        # Write hparams into this run's own folder (run_name=".") rather than a timestamped
        # subfolder, so the event files stay in one place.
        self._writer.add_hparams(clean, {k: float(v) for k, v in metrics.items()}, run_name=".")

    def flush(self) -> None:
        """Write what is buffered."""
        self._writer.flush()

    def close(self) -> None:
        """Release the writer."""
        self._writer.close()


def log_episodes(
    logger: Logger,
    name: str,
    sim: SimResult,
    layout: Sequence[tuple[str, int]],
    reference: torch.Tensor,
) -> None:
    """Tracking curves and per-step metrics of one controller's batch of episodes.

    Args:
        logger: where the scalars go.
        name: the controller's name.
        sim: its closed-loop records.
        layout: ``(reference, repeat)`` of every episode of the batch.
        reference: ``(B, T, D)`` the references the batch tracked [deg].
    """
    import numpy as np

    # Plain floats up front: indexing tensors element by element cost ~90 µs per value.
    state, meas, theta = (t.detach().cpu().double().numpy()
                          for t in (sim.state, sim.measurement, sim.theta))
    ref = reference.detach().cpu().double().numpy()
    tags = [[(f"{base}/{dof}/reference", f"{base}/{dof}/state", f"{base}/{dof}/measured",
              f"{base}/{dof}/commanded") for dof in DOF_NAMES]
            for base in (f"track/{name}/{ref_name}/rep{rep}" for ref_name, rep in layout)]
    finite_meas = np.isfinite(meas)
    # One event per step holding every episode's values: the same (tag, step, value) data
    # to TensorBoard as one event per episode and step, in 25x fewer events for a batch of
    # 25 (each event costs ~100 µs in the writer, which then stalled the loop).
    for k in range(state.shape[1]):
        vals: dict[str, float] = {}
        for b, episode_tags in enumerate(tags):
            for d, (t_ref, t_state, t_meas, t_cmd) in enumerate(episode_tags):
                vals[t_ref] = ref[b, k + 1, d]
                vals[t_state] = state[b, k, d]
                if finite_meas[b, k, d]:
                    vals[t_meas] = meas[b, k, d]
                vals[t_cmd] = theta[b, k, d]
        logger.scalars(vals, k + 1)
    ess = sim.ess.detach().cpu().double().numpy()
    ierr = np.abs(sim.identifier_error.detach().cpu().double().numpy())
    solve_ms = sim.solve_time.detach().cpu().double().numpy() * 1e3
    groups = [(f"metrics/{name}/{ref_name}", [b for b, (n, _) in enumerate(layout)
                                              if n == ref_name])
              for ref_name in sorted({n for n, _ in layout})]
    for k in range(state.shape[1]):
        vals = {}
        for pre, idx in groups:
            vals[f"{pre}/solve_ms"] = float(solve_ms[k])
            e = _nan_mean(ess[idx, k])
            if e is not None:
                vals[f"{pre}/ess"] = e
            ie = _nan_mean(ierr[idx, k])
            if ie is not None:
                vals[f"{pre}/identifier_abs_error"] = ie
        logger.scalars(vals, k + 1)


def _nan_mean(values: Any) -> float | None:
    """Mean of the finite entries of a numpy array; ``None`` when there is none."""
    import numpy as np

    v = values[np.isfinite(values)]
    return float(v.mean()) if v.size else None


def run_hparams(cfg: RunConfig) -> dict[str, Any]:
    """The run's scalar settings as flat dotted keys (TensorBoard's hparams table).

    Raises:
        TypeError: ``cfg`` is not a RunConfig (an AttributeError from inside before).
    """
    from .config import RunConfig

    if not isinstance(cfg, RunConfig):
        raise TypeError(f"cfg must be a RunConfig, got {type(cfg).__name__}")
    flat: dict[str, Any] = {}

    def walk(prefix: str, obj: Any) -> None:
        if dataclasses.is_dataclass(obj):
            for f in dataclasses.fields(obj):
                walk(f"{prefix}{f.name}.", getattr(obj, f.name))
        elif isinstance(obj, (bool, int, float, str)):
            flat[prefix[:-1]] = obj

    for section in ("mppi", "mpc", "kalman", "rbf", "plant", "noise", "limits", "cost"):
        walk(f"{section}.", getattr(cfg, section))
    flat["experiment.controllers"] = ",".join(s.name for s in cfg.experiment.controllers)
    return flat


def final_metrics(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """``hparam/<controller>/ratio_<dof>`` and ``.../ms_per_step`` means over all episodes,
    and ``hparam/<controller>/nonfinite_ratios``: how many of its ratio values are not finite
    (a diverged episode), which the means leave out, as the tables say "(k of n not finite)";
    a mean is NaN where no value is finite.

    Raises:
        TypeError, ValueError: ``rows`` is not a sequence of rows holding ``controller``,
            the ``ratio_<dof>`` columns and ``ms_per_step`` (a bare KeyError before).
    """
    from .metrics import mean_std
    from .results import check_rows

    check_rows(rows, ("controller", *(f"ratio_{dof}" for dof in DOF_NAMES), "ms_per_step"))
    out: dict[str, float] = {}
    for ctrl in sorted({r["controller"] for r in rows}):
        sel = [r for r in rows if r["controller"] == ctrl]
        nonfinite = 0
        for dof in DOF_NAMES:
            stats = mean_std([r[f"ratio_{dof}"] for r in sel])
            out[f"hparam/{ctrl}/ratio_{dof}"] = stats.mean
            nonfinite += stats.nonfinite
        out[f"hparam/{ctrl}/nonfinite_ratios"] = float(nonfinite)
        out[f"hparam/{ctrl}/ms_per_step"] = mean_std([r["ms_per_step"] for r in sel]).mean
    return out
