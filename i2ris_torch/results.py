"""``results.csv`` (one row per episode), run folders and resuming an interrupted run.

A row holds one episode of one controller: its reference, repeat and seed, the RMSE per DoF
of the true tip angle and of the measurement, the noise floor and their ratio
(``docs/method.md`` §8), the identifier's one-step error, the mean ESS, data faults, and the
time per control step.
"""

from __future__ import annotations

import csv
import datetime as _dt
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from .config import (
    ConfigError,
    ExperimentConfig,
    RunConfig,
    config_to_dict,
    is_plain_name,
    load_config,
)
from .sim import SimResult
from .trajectories import reference_key
from .types import DOF_NAMES, require_path

__all__ = [
    "CSV_COLUMNS",
    "TIMING_COLUMNS",
    "episode_rows",
    "write_results_csv",
    "read_results_csv",
    "make_run_dir",
    "check_output_file",
    "check_plain_name",
    "check_rows",
    "check_resume",
    "error_line",
    "complete_rows",
]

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
_INT_COLUMNS = ("repeat", "seed", "dropped", "skipped_updates")
_STR_COLUMNS = ("controller", "reference")


def nan_mean(t: torch.Tensor) -> float:
    """Mean of the finite entries (NaN when there are none)."""
    v = t[torch.isfinite(t)]
    return float(v.mean()) if v.numel() else float("nan")


def episode_rows(
    name: str,
    sim: SimResult,
    layout: Sequence[tuple[str, int]],
    seed: int,
    batched_us: float,
) -> list[dict[str, Any]]:
    """One row per episode ``b`` of ``sim``; ``layout[b]`` is its (reference, repeat).

    ``ms_per_step`` is NaN until the timing runs fill it in.
    """
    rows = []
    rm, rmz, fl = sim.rmse.cpu(), sim.rmse_measured.cpu(), sim.noise_floor.cpu()
    ierr = torch.sqrt(
        torch.nanmean(sim.identifier_error.cpu().double().square(), dim=1)
    )  # (B, D)
    for b, (ref, rep) in enumerate(layout):
        row: dict[str, Any] = {"controller": name, "reference": ref, "repeat": rep, "seed": seed}
        for d, dof in enumerate(DOF_NAMES):
            row[f"rmse_{dof}"] = float(rm[b, d])
            row[f"rmse_meas_{dof}"] = float(rmz[b, d])
            row[f"floor_{dof}"] = float(fl[b, d])
            row[f"ratio_{dof}"] = float(rm[b, d] / fl[b, d]) if fl[b, d] > 0 else float("nan")
            row[f"ident_err_{dof}"] = float(ierr[b, d])
        row["ess_mean"] = nan_mean(sim.ess[b].cpu())
        row["dropped"] = int(sim.dropped[b].sum())
        row["skipped_updates"] = int(sim.skipped_updates[b].sum())
        row["ms_per_step"] = float("nan")
        row["batched_us_per_episode_step"] = batched_us
        rows.append(row)
    return rows


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return v


def check_rows(rows: object, keys: Iterable[str] = CSV_COLUMNS, arg: str = "rows") -> None:
    """Raise unless ``rows`` is a sequence of mappings that all hold ``keys``.

    For the functions that take episode rows from a caller (a missing key was a bare
    ``KeyError: 'reference'`` from deep inside, naming neither the row nor the argument).

    Raises:
        TypeError: ``rows`` is not a sequence (a string, None) or a row not a mapping.
        ValueError: naming ``arg``, the row and the first missing key.
    """
    if isinstance(rows, (str, bytes)) or not isinstance(rows, Sequence):
        raise TypeError(f"{arg} must be a sequence of result rows (dicts), got "
                        f"{type(rows).__name__}")
    keys = tuple(keys)
    needed = ("every column of results.CSV_COLUMNS" if keys == CSV_COLUMNS
              else f"the keys {list(keys)}")
    for i, row in enumerate(rows):
        if not isinstance(row, Mapping):
            raise TypeError(f"{arg}[{i}] must be a mapping of column to value, got "
                            f"{type(row).__name__}")
        for key in keys:
            if key not in row:
                raise ValueError(f"{arg}[{i}] has no {key!r}; a result row needs {needed}")


def write_results_csv(path: str | Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """Write ``rows`` atomically (a temporary file, then a rename).

    Raises:
        TypeError: ``path`` is not a path, or ``rows`` not a sequence of mappings.
        ValueError: a row lacks a column of :data:`CSV_COLUMNS`, or ``path`` is a folder
            (checked before anything is written).
    """
    path = require_path("path", path)
    check_rows(rows)
    if path.is_dir():
        # The rename of <path>.tmp onto a folder failed with IsADirectoryError, and left
        # the temporary file behind.
        raise ValueError(f"{path}: is a folder; give the file to write (e.g. "
                         f"{path / 'results.csv'})")
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(CSV_COLUMNS))
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r[k]) for k in CSV_COLUMNS})
    tmp.replace(path)


def read_results_csv(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a ``results.csv`` with their types back (``nan`` for missing numbers).

    Raises:
        TypeError: ``path`` is not a path.
        ValueError: the file is not a results table of this version (names the file).
    """
    path = require_path("path", path)
    try:
        with path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames is None:
                return []
            if tuple(reader.fieldnames) != CSV_COLUMNS:
                raise ValueError(f"{path}: columns {reader.fieldnames} are not {list(CSV_COLUMNS)}")
            rows = []
            for line, raw in enumerate(reader, start=2):
                if None in raw:
                    # DictReader keeps fields past the header under the key None: the row
                    # was read as if they were not there.
                    raise ValueError(f"{path}: line {line} has {len(raw[None])} field(s) more "
                                     f"than the {len(CSV_COLUMNS)} columns")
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


def error_line(err: BaseException, limit: int = 300) -> str:
    """``"TypeName: first line of the message"`` (at most ``limit`` characters of it), for an
    entry point that reports an unforeseen failure in one line."""
    first = (str(err).strip().splitlines() or [""])[0][:limit]
    return f"{type(err).__name__}: {first}"


def check_thread_count(threads: int, arg: str = "--threads") -> int:
    """``threads`` if this machine has at least that many CPU cores.

    More threads than cores time nothing useful, and at ~1e5 OpenMP's thread creation hits
    the process limit and the process dies of a segmentation fault without a message.

    Raises:
        ValueError: one line naming ``arg``.
    """
    cores = os.cpu_count() or 1
    if threads > cores:
        raise ValueError(f"{arg} {threads}: more than the {cores} CPU cores of this machine")
    return threads


#: Figure formats of matplotlib's default backends, by file suffix.
FIGURE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".eps", ".ps", ".tif", ".tiff",
                   ".webp")


def check_figure_file(path: str | Path, arg: str = "--out") -> Path:
    """:func:`check_output_file` for a figure: also a suffix matplotlib writes. Without one,
    matplotlib writes ``<path>.png`` beside the name given, and a script reported the name.

    Raises:
        ValueError: one line naming ``arg``.
    """
    p = check_output_file(path, arg)
    if p.suffix.lower() not in FIGURE_SUFFIXES:
        raise ValueError(f"{arg} {p}: give a figure file ending in one of "
                         f"{', '.join(FIGURE_SUFFIXES)}")
    return p


def check_output_file(path: str | Path, arg: str = "--out") -> Path:
    """``path`` as a file that a script can write when it has finished, checked before the
    work starts, so that a long benchmark never ends in a failed write.

    Raises:
        TypeError: ``path`` is not a path (names ``arg``).
        ValueError: one line naming ``arg``, when ``path`` is a folder, or its folder is a
            file or cannot be created or written.
    """
    p = require_path(arg, path)
    if p.is_dir():
        raise ValueError(f"{arg} {p}: is a folder; give a file name (e.g. {p / 'out.json'})")
    folder = p.parent
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{arg} {p}: {existing} is not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"{arg} {p}: cannot write in {existing}")
    if p.exists() and not os.access(p, os.W_OK):
        raise ValueError(f"{arg} {p}: the file is not writable")
    return p


def check_plain_name(name: object, arg: str = "name") -> str:
    """``name`` if it can name a folder inside another: the rule of ``RunConfig.name``
    (:func:`~.config.is_plain_name`).

    Raises:
        TypeError: ``name`` is not a string.
        ValueError: naming ``arg``, for an empty name, one with ``/``, ``\\`` or NUL, or
            dots only (a path that would leave the folder it is made in).
    """
    if not isinstance(name, str):
        raise TypeError(f"{arg} must be a string, got {type(name).__name__}")
    if not is_plain_name(name):
        raise ValueError(f"{arg} {name!r}: must be a plain folder name (not empty, no '/', "
                         f"'\\' or NUL, not dots only)")
    return name


def make_run_dir(root: str | Path, name: str, out: str | Path | None = None) -> Path:
    """A new run folder: ``out`` (must not exist or be empty) or ``root/name-<time>[-n]``.

    Raises:
        TypeError: ``root`` or ``out`` is not a path, or ``name`` not a string.
        ValueError: ``out`` is a file or a folder that is not empty; ``name`` is not a plain
            folder name (:func:`check_plain_name`); ``root`` is, or lies below, a file.
    """
    if out is not None:
        p = require_path("--out", out)
        if p.exists() and not p.is_dir():
            raise ValueError(f"--out {p}: is a file, not a folder; choose a new folder")
        if p.exists() and any(p.iterdir()):
            raise ValueError(f"--out {p}: folder exists and is not empty; choose a new one")
        p.mkdir(parents=True, exist_ok=True)
        return p
    # RunConfig checks its name, but a caller's could hold '../..' and leave root.
    check_plain_name(name, "name")
    root = require_path("--root", root)
    existing = root
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        # mkdir's NotADirectoryError named the run folder, not the --root given.
        raise ValueError(f"--root {root}: {existing} is a file, not a folder")
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = root / f"{name}-{stamp}"
    p, n = base, 1
    while p.exists():
        p = base.with_name(f"{base.name}-{n}")
        n += 1
    p.mkdir(parents=True)
    return p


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


def check_resume(cfg: RunConfig, run_dir: str | Path) -> list[dict[str, Any]]:
    """Check that ``run_dir`` is a run folder of exactly ``cfg``; return its finished rows.

    Raises:
        ConfigError: no ``config.yaml`` there, or it differs from ``cfg`` (names the first
            differing key).
        ValueError: ``run_dir`` is not a folder, or its ``results.csv`` is unreadable,
            holds one episode twice with different values, or holds an episode that is not
            one of ``cfg``'s (a controller, reference, seed or repeat it does not run: the
            resumed run would write the file without it).
    """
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
    rows = read_results_csv(csv_path) if csv_path.is_file() else []
    exp = cfg.experiment
    names = {spec.name for spec in exp.controllers}
    references = {reference_key(name) for name in exp.references}  # a .csv one by its stem
    seen: dict[tuple[Any, ...], int] = {}
    for i, row in enumerate(rows):
        episode = (row["controller"], row["reference"], row["repeat"], row["seed"])
        if (row["controller"] not in names or row["reference"] not in references
                or row["seed"] not in exp.seeds or not 0 <= row["repeat"] < exp.repeats):
            # csv_rows() writes only the config's episodes: this finished row was dropped.
            raise ValueError(
                f"{csv_path}: line {i + 2} holds an episode that the config does not run "
                f"({episode[0]}, {episode[1]}, repeat {episode[2]}, seed {episode[3]}); "
                f"resuming would drop it: move it out, or start a new run folder")
        first = seen.setdefault(episode, i)
        if first != i and rows[first] != row:
            # The later one won silently and went into the table.
            raise ValueError(
                f"{csv_path}: line {i + 2} repeats the episode of line {first + 2} "
                f"({episode[0]}, {episode[1]}, repeat {episode[2]}, seed {episode[3]}) with "
                f"other values; remove the wrong one to resume")
    return rows


def complete_rows(
    previous: Sequence[dict[str, Any]],
    name: str,
    seed: int,
    layout: Sequence[tuple[str, int]],
    exp: ExperimentConfig,
) -> list[dict[str, Any]] | None:
    """The earlier rows of controller ``name`` and ``seed`` if they hold every episode of
    ``layout`` (and their timing when timing runs are on), in layout order; else ``None``."""
    by_key = {(r["reference"], r["repeat"]): r for r in previous
              if r["controller"] == name and r["seed"] == seed}
    if any(k not in by_key for k in layout):
        return None
    rows = [by_key[k] for k in layout]
    if seed == exp.seeds[0]:
        timed = min(exp.timing_episodes, exp.repeats)
        if any(r["repeat"] < timed and not math.isfinite(r["ms_per_step"]) for r in rows):
            return None  # interrupted during its timing runs: run it again
    return rows
