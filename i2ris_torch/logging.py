"""Injected logging: library code returns metrics, a :class:`Logger` writes them.

Tags are namespaced ``<section>/<controller>/<reference>/...`` so that TensorBoard groups
them by section (``track``, ``metrics``, ``figures``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

__all__ = ["Logger", "NullLogger", "TensorBoardLogger"]


class Logger(Protocol):
    """What the experiment needs from a logger."""

    def scalar(self, tag: str, value: float, step: int) -> None: ...

    def scalars(self, tag_values: Mapping[str, Any], step: int) -> None: ...

    def figure(self, tag: str, figure: Any, step: int = 0) -> None: ...

    def hparams(self, hparams: Mapping[str, Any], metrics: Mapping[str, float]) -> None: ...

    def flush(self) -> None: ...

    def close(self) -> None: ...


class NullLogger:
    """Discards everything."""

    def scalar(self, tag: str, value: float, step: int) -> None:
        return None

    def scalars(self, tag_values: Mapping[str, Any], step: int) -> None:
        return None

    def figure(self, tag: str, figure: Any, step: int = 0) -> None:
        return None

    def hparams(self, hparams: Mapping[str, Any], metrics: Mapping[str, float]) -> None:
        return None

    def flush(self) -> None:
        return None

    def close(self) -> None:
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
        self._writer.add_scalar(tag, float(value), global_step=step)

    def scalars(self, tag_values: Mapping[str, Any], step: int) -> None:
        for tag, value in tag_values.items():
            self._writer.add_scalar(tag, float(value), global_step=step)

    def figure(self, tag: str, figure: Any, step: int = 0) -> None:
        self._writer.add_figure(tag, figure, global_step=step, close=False)

    def hparams(self, hparams: Mapping[str, Any], metrics: Mapping[str, float]) -> None:
        clean = {k: _hparam_value(v) for k, v in hparams.items()}
        # Write hparams into this run's own folder (run_name=".") rather than a timestamped
        # subfolder, so the event files stay in one place.
        self._writer.add_hparams(clean, {k: float(v) for k, v in metrics.items()}, run_name=".")

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()
