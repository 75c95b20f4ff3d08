"""Argument checks shared by the models' public constructors, loaders and fitting functions
(one line naming the argument instead of an error from inside torch, numpy or sklearn)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from ..config import SKLEARN_SEED_LIMIT
from ..types import whole_number


def check_dtype_device(dtype: object, device: object) -> None:
    """Raise naming ``dtype`` or ``device`` unless they are what ``Module.to`` takes.

    Checked before an asset is read: a string dtype would otherwise fail in ``.to()`` with
    "invalid combination of arguments", and a bad device string with a ``RuntimeError``
    naming no argument.
    """
    if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TypeError(f"dtype must be a floating-point torch.dtype or None, got {dtype!r}")
    if device is None:
        return
    try:
        torch.device(device)  # type: ignore[call-overload]
    except TypeError:
        raise TypeError(f"device must be a torch.device, a device string or None, got "
                        f"{device!r}") from None
    except RuntimeError:
        raise ValueError(f"device must be a valid torch device string (such as 'cpu' or "
                         f"'cuda:0'), got {device!r}") from None


def grid_points(name: str, value: object, least: int) -> int:
    """``value`` as a whole number ``>= least`` (grid sizes, iteration counts)."""
    n = whole_number(name, value)
    if n < least:
        raise ValueError(f"{name} must be >= {least}, got {n}")
    return n


def sklearn_seed(name: str, value: object) -> int:
    """A seed for scikit-learn's ``random_state``, checked here: its own error names
    ``random_state``, not the argument (the config's bound is the same)."""
    seed = whole_number(name, value)
    if not 0 <= seed < SKLEARN_SEED_LIMIT:
        raise ValueError(f"{name} must be in [0, 2**32), got {seed}")
    return seed


def read_metadata(js: Path, what: str) -> dict[str, Any]:
    """An asset's ``.json`` metadata as a dict; ``ValueError`` naming the file (``what``: the
    kind of model, for the message) when it cannot be read or is not a JSON object."""
    try:
        meta = json.loads(js.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{js}: cannot read {what} metadata: {err}") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{js}: {what} metadata must be a JSON object")
    return meta
