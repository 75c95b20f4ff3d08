"""Hyperparameter studies on Optuna: search spaces, the tuning objective, workers, outputs.

What ``eval/tune.py`` calls. A study tunes the settings named in a search-space file (one
entry per dotted config key) for ONE controller of a base config, on the tuning split of
``docs/method.md`` §9: the tuning references (``experiment.tuning_references``, or the
evaluation references when that is empty) and the tuning seeds (``experiment.tuning_seeds``),
never the evaluation seeds. A trial applies its sampled values as dotted overrides of the
base config and runs that controller once per tuning reference (``run_experiment`` in a
temporary folder, no timing runs, no TensorBoard, no figures). Its objective is the worst,
over references and DoFs, mean-over-repeats-and-seeds ratio RMSE / noise floor; the mean of
those means is kept in ``trial.user_attrs["mean_ratio"]`` and breaks ties when the best trial
is chosen. After each reference the worst ratio so far is reported as the intermediate value
of step ``i`` and a median pruner may stop the trial.

``multi_objective`` studies minimise (worst ratio, ms per control step). The time is the
paper's metric, measured by a short timing run of the trial (one episode per tuning
reference at B = 1 on ``experiment.timing_threads`` threads, its first
``experiment.timing_steps`` steps, or 30 where that is 0, less the warm-up), not the batched
µs per episode-step column, which measures throughput of the whole batch and changes with
the batch size. Optuna cannot prune multi-objective trials, so those studies run without a
pruner.

Storage: an RDB storage through SQLAlchemy, by default the SQLite file ``<out>/study.db``
(any RDB URL, e.g. PostgreSQL, lets workers on many machines share one study). RDB storage is
used rather than a journal file because Optuna's heartbeat works only with it: every running
trial records a heartbeat every ``heartbeat`` seconds, and a trial whose heartbeat is older
than ``3 * heartbeat`` (a worker killed mid-trial) is marked FAIL when any worker starts its
next trial and when a study run starts or ends. Rerunning with the same folder resumes the
study (``load_if_exists``); the study stores its base config, search space, controller and
objectives, and refuses to resume with different ones.

Trial budget: ``n_trials`` counts trials in total over every worker and every run of the
study (COMPLETE, PRUNED, FAIL and RUNNING), except the trials an interrupt stopped (FAIL with
``error: interrupted``): rerunning the command after a Ctrl-C runs them again. A worker
checks the count and starts its trial under a lock file in the study folder, so local
workers stop at exactly ``n_trials``; workers
on other machines do not share that lock and can overshoot by at most one trial each when
they start at the same moment (the same bound as Optuna's ``MaxTrialsCallback``).

Sampling is TPE with a seed. The sampler is re-seeded for every trial from (seed, trial
number), so one worker with a seed gives the same trials run after run, a resumed study does
not repeat the random start-up points of its first run, and parallel workers never draw the
same start-up point.

Outputs in the study folder: ``study.csv`` (one row per trial), ``best.yaml`` (the full base
config with the best trial's values applied, runnable by ``eval/run.py``), ``summary.yaml``
(counts per state, pruned included, and the best trial), PNG plots through
``optuna.visualization.matplotlib`` and per-trial TensorBoard hparams under ``tensorboard/``.
:func:`evaluate_best` runs ``best.yaml`` on the evaluation seeds and references into
``<out>/evaluation/``.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import decimal
import difflib
import functools
import json
import math
import multiprocessing
import os
import signal
import socket
import sqlite3
import tempfile
import threading
import time
import types
import typing
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from .config import (
    ConfigError,
    ControllerSpec,
    RunConfig,
    _UniqueKeyLoader,
    config_to_dict,
    dump_config,
    load_config,
)

if typing.TYPE_CHECKING:
    import optuna

    from .experiment import ExperimentResult

__all__ = [
    "SpaceEntry",
    "load_space",
    "TuningError",
    "StudyInterrupted",
    "StudySetup",
    "StudyProgress",
    "StudySummary",
    "prepare_study",
    "run_study",
    "write_outputs",
    "evaluate_best",
    "trial_overrides",
    "worst_and_mean_ratio",
]

# Steps of a multi-objective trial's timing episode (the first few are warm-up, skipped).
_TIMING_STEPS = 30
_FINISHED = ("COMPLETE", "PRUNED", "FAIL")
# Space entry fields.
_ENTRY_FIELDS = ("low", "high", "log", "step", "type", "choices")


class TuningError(ValueError):
    """A study cannot be set up or run (bad storage URL, mismatched study, worker failure)."""


class StudyInterrupted(Exception):
    """The study was interrupted (Ctrl-C); finished trials are kept and the outputs written."""

    def __init__(self, summary: StudySummary) -> None:
        self.summary = summary
        super().__init__(f"study interrupted; finished trials kept in {summary.study_dir}")


# --------------------------------------------------------------------------------------------
# Search space
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SpaceEntry:
    """One tuned setting: a dotted config key and its distribution.

    ``kind`` is ``float`` or ``int`` (a range ``low``..``high``, optionally ``log`` or on a
    ``step`` grid) or ``categorical`` (``choices``).
    """

    key: str
    kind: Literal["float", "int", "categorical"]
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: float | None = None
    choices: tuple[Any, ...] = ()

    def suggest(self, trial: optuna.Trial) -> Any:
        """Draw this setting's value for ``trial``."""
        if self.kind == "categorical":
            return trial.suggest_categorical(self.key, list(self.choices))
        assert self.low is not None and self.high is not None
        if self.kind == "int":
            step = 1 if self.step is None else int(self.step)
            return trial.suggest_int(self.key, int(self.low), int(self.high), step=step,
                                     log=self.log)
        return trial.suggest_float(self.key, float(self.low), float(self.high), step=self.step,
                                   log=self.log)

    def to_dict(self) -> dict[str, Any]:
        """Plain (JSON and YAML) view, as written in a search-space file."""
        if self.kind == "categorical":
            return {"choices": list(self.choices)}
        out: dict[str, Any] = {"low": self.low, "high": self.high, "type": self.kind}
        if self.log:
            out["log"] = True
        if self.step is not None:
            out["step"] = self.step
        return out


def _setting_types() -> dict[str, Any]:
    """Every scalar setting of :class:`RunConfig` as ``{dotted key: annotation}``."""
    out: dict[str, Any] = {}

    def walk(cls: type, prefix: str) -> None:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            tp = hints[f.name]
            if dataclasses.is_dataclass(tp):
                walk(tp, f"{prefix}{f.name}.")  # type: ignore[arg-type]
            else:
                out[f"{prefix}{f.name}"] = tp

    walk(RunConfig, "")
    return out


def _scalar_kind(tp: Any) -> str | None:
    """``int``, ``float``, ``bool``, ``str`` or ``literal`` for a scalar annotation, else None."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return _scalar_kind(inner[0]) if len(inner) == 1 else None
    if origin is Literal:
        return "literal"
    if tp in (int, float, bool, str):
        return tp.__name__
    return None


def _override(key: str, value: Any) -> str:
    """A dotted ``key=value`` override; JSON is YAML, and floats keep their exact value."""
    return f"{key}={json.dumps(value)}"


def trial_overrides(params: Mapping[str, Any]) -> list[str]:
    """The dotted ``key=value`` overrides that apply a trial's sampled values to the base."""
    return [_override(k, v) for k, v in params.items()]


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(
        value)


def _as_number(value: Any) -> Any:
    """A numeric string as a float (PyYAML reads ``1e-3`` as a string, the config loader
    takes it as a number), anything else as it is."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def _parse_entry(key: str, raw: Any, kind: str, fail: Callable[[str], typing.NoReturn]
                 ) -> SpaceEntry:
    if not isinstance(raw, Mapping):
        fail(f"expected a mapping such as {{low: 0.01, high: 0.1}} or {{choices: [...]}}, "
             f"got {raw!r}")
    unknown = [f for f in raw if f not in _ENTRY_FIELDS]
    if unknown:
        close = difflib.get_close_matches(str(unknown[0]), _ENTRY_FIELDS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        fail(f"unknown entry field {unknown[0]!r}{hint} (fields: {', '.join(_ENTRY_FIELDS)})")
    if "choices" in raw:
        extra = [f for f in raw if f != "choices"]
        if extra:
            fail(f"choices cannot be combined with {', '.join(map(str, extra))}")
        choices = raw["choices"]
        if not isinstance(choices, list) or not choices:
            fail(f"choices must be a non-empty list, got {choices!r}")
        if any(isinstance(c, (dict, list)) for c in choices):
            fail(f"choices must be plain values (numbers, strings, true/false), got {choices!r}")
        if len({json.dumps(c) for c in choices}) != len(choices):
            fail(f"choices repeat a value: {choices!r}")
        return SpaceEntry(key, "categorical", choices=tuple(choices))
    missing = [f for f in ("low", "high") if f not in raw]
    if missing:
        fail(f"missing {' and '.join(missing)}: give low and high, or choices")
    if kind not in ("int", "float"):
        fail(f"is not a numeric setting ({kind}); give choices instead of low/high")
    low, high = _as_number(raw["low"]), _as_number(raw["high"])
    for name, v in (("low", low), ("high", high)):
        if not _number(v):
            fail(f"{name} must be a finite number, got {v!r}")
    if low >= high:
        fail(f"low must be < high, got low={low!r} >= high={high!r}")
    log = raw.get("log", False)
    if not isinstance(log, bool):
        fail(f"log must be true or false, got {log!r}")
    if log and low <= 0:
        fail(f"log needs low > 0, got low={low!r}")
    typ = raw.get("type", "int" if kind == "int" else "float")
    if typ not in ("int", "float"):
        fail(f"type must be int or float, got {typ!r}")
    if kind == "int" and typ != "int":
        fail("is an integer setting; use type: int")
    step = _as_number(raw.get("step"))
    if step is not None:
        if not _number(step) or step <= 0:
            fail(f"step must be a number > 0, got {step!r}")
        if log:
            fail("step cannot be combined with log")
        # Optuna would lower high to the last point of the grid, with a warning only.
        span = decimal.Decimal(str(high)) - decimal.Decimal(str(low))
        if span % decimal.Decimal(str(step)) != 0:
            fail(f"high - low must be a multiple of step, got low={low!r}, high={high!r}, "
                 f"step={step!r}")
    if typ == "int":
        for name, v in (("low", low), ("high", high), ("step", step)):
            if v is not None and float(v) != int(v):
                fail(f"{name} must be an integer for type int, got {v!r}")
        return SpaceEntry(key, "int", int(low), int(high), log,
                          None if step is None else int(step))
    return SpaceEntry(key, "float", float(low), float(high), log,
                      None if step is None else float(step))


def _entry_values(entry: SpaceEntry) -> list[Any]:
    if entry.kind == "categorical":
        return list(entry.choices)
    return [entry.low, entry.high]


def load_space(
    path: str | Path,
    config: str | Path | None = None,
    overrides: Sequence[str] = (),
    controller: ControllerSpec | None = None,
) -> tuple[SpaceEntry, ...]:
    """Read and validate a search-space file against the config schema.

    Every entry is checked before any trial runs: the key must be a scalar setting of the
    config (an unknown key names the closest valid one), the bounds must make sense (low <
    high, log with low > 0, low/high or choices present, no unknown entry field), and low,
    high and every choice must each give a valid config when set on ``config`` plus
    ``overrides``. With ``controller``, ``mppi.*`` keys need an MPPI controller and ``mpc.*``
    keys an MPC one, and a key the controller's own ``overrides`` set (which would shadow the
    sampled value) is refused.

    Raises:
        ConfigError: naming the space file and the dotted key.
    """
    spath = str(path)
    p = Path(path)
    if not p.is_file():
        raise ConfigError("search space file not found", path=spath)
    try:
        raw = yaml.load(p.read_text(), Loader=_UniqueKeyLoader)
    except ConfigError as err:
        raise ConfigError(err.detail, key=err.key, path=spath) from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read file: {err}", path=spath) from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise ConfigError(f"YAML syntax error{where}: {problem}", path=spath) from None
    if raw is None:
        raise ConfigError("file is empty; give one entry per dotted config key", path=spath)
    if not isinstance(raw, dict):
        raise ConfigError("top level must be a mapping of dotted config keys to entries",
                          path=spath)
    settings = _setting_types()
    entries: list[SpaceEntry] = []
    from .experiment import validate_config

    for key, value in raw.items():
        key = str(key)

        def fail(message: str, key: str = key) -> typing.NoReturn:
            raise ConfigError(message, key=key, path=spath)

        if key not in settings:
            close = difflib.get_close_matches(key, list(settings), n=1, cutoff=0.5)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            fail(f"unknown config key{hint}")
        if key == "name":
            fail("the run's name labels its folder and is not a setting; it cannot be tuned")
        if key.startswith("experiment."):
            fail("experiment settings define the evaluation protocol (docs/method.md §9) and "
                 "are not tuned; set them in the config or with --set")
        kind = _scalar_kind(settings[key])
        if kind is None:
            fail("is not a scalar setting and cannot be tuned")
        entry = _parse_entry(key, value, kind, fail)
        if controller is not None:
            section, _, name = key.partition(".")
            if section in ("mppi", "mpc") and section != controller.type:
                fail(f"tunes nothing: controller {controller.name!r} is of type "
                     f"{controller.type!r}")
            if section == controller.type and name in controller.overrides:
                fail(f"is shadowed by the overrides of controller {controller.name!r} "
                     f"({name}: {controller.overrides[name]!r}); remove it there")
        for what, v in zip(("low", "high") if entry.kind != "categorical" else
                           ("choice",) * len(entry.choices), _entry_values(entry), strict=True):
            try:
                # The run-level checks too (noise.process_coeff = 0 has no noise floor for
                # the ratios): a choice that passed the schema alone failed every trial.
                validate_config(load_config(config, [*overrides, _override(key, v)]), config)
            except ConfigError as err:
                if err.key == key:
                    fail(f"{what} {v!r} is out of range: {err.detail}")
                # A problem of the base config itself (or a cross-field check).
                fail(f"{what} {v!r} gives an invalid config: {err}")
        entries.append(entry)
    return tuple(entries)


# --------------------------------------------------------------------------------------------
# Setup
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StudySetup:
    """A validated study: what every worker needs (plain values, so it pickles).

    Attributes:
        config: base config file; ``overrides`` its dotted ``--set`` overrides.
        space_path: the search-space file; ``space`` its entries.
        controller: the tuned controller's name (the others are not run).
        study_name: the study's name in the storage.
        storage: the storage URL (RDB, e.g. ``sqlite:///<out>/study.db``).
        study_dir: the study folder (outputs, lock file).
        n_trials: trials in total over all workers and runs; ``None`` = no limit.
        timeout: seconds after which this run's workers start no new trial.
        workers: local worker processes.
        seed: the sampler's seed.
        multi_objective: minimise (worst ratio, ms per step) instead of the worst ratio.
        heartbeat: heartbeat interval [s]; a trial silent for 3x that is marked FAIL.
        prune_startup: trials that finish before the median pruner prunes any.
        tuning_references: the references a trial runs (in this order: steps).
        tuning_seeds: the seeds a trial runs.
    """

    config: str
    overrides: tuple[str, ...]
    space_path: str
    space: tuple[SpaceEntry, ...]
    controller: str
    study_name: str
    storage: str
    study_dir: str
    n_trials: int | None = 20
    timeout: float | None = None
    workers: int = 1
    seed: int = 0
    multi_objective: bool = False
    heartbeat: int = 30
    prune_startup: int = 5
    tuning_references: tuple[str, ...] = ()
    tuning_seeds: tuple[int, ...] = ()

    @property
    def objective_names(self) -> list[str]:
        """Names of the objectives, in order."""
        return ["worst_ratio", "ms_per_step"] if self.multi_objective else ["worst_ratio"]

    def fingerprint(self) -> dict[str, Any]:
        """What must not change when a study resumes (stored in the study's user attrs)."""
        base = load_config(self.config, self.overrides)
        data = {
            "base_config": config_to_dict(base),
            "space": {e.key: e.to_dict() for e in self.space},
            "controller": self.controller,
            "objectives": self.objective_names,
        }
        return json.loads(json.dumps(data))


@dataclass(frozen=True)
class StudyProgress:
    """Where a study stands: finished trials over all workers, the budget, the best value."""

    finished: int
    total: int | None
    best: float | None


@dataclass
class StudySummary:
    """What a study run produced (see ``summary.yaml``)."""

    study_dir: Path
    study_name: str
    storage: str
    counts: dict[str, int] = field(default_factory=dict)
    best_number: int | None = None
    best_values: list[float] = field(default_factory=list)
    best_mean_ratio: float | None = None
    best_params: dict[str, Any] = field(default_factory=dict)
    best_config: Path | None = None
    pareto: list[int] = field(default_factory=list)
    plots: list[str] = field(default_factory=list)
    plots_skipped: dict[str, str] = field(default_factory=dict)
    mean_trial_s: float | None = None
    wall_s: float = 0.0
    interrupted: bool = False
    #: The error of the first failed trial (``study.csv`` has every trial's), if any failed.
    first_error: str | None = None


def _redact(url: str) -> str:
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001 - an unparsable URL is reported when it is opened
        return url


def _controller_spec(cfg: RunConfig, name: str | None, path: str) -> ControllerSpec:
    specs = cfg.experiment.controllers
    if not specs:
        raise ConfigError("the config has no controller to tune", key="experiment.controllers",
                          path=path)
    if name is None:
        return specs[0]
    for spec in specs:
        if spec.name == name:
            return spec
    names = [s.name for s in specs]
    close = difflib.get_close_matches(name, names, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise ConfigError(f"--controller {name!r} is not a controller of the config {names}{hint}",
                      key="experiment.controllers", path=path)


def prepare_study(
    config: str | Path,
    space: str | Path,
    *,
    overrides: Sequence[str] = (),
    controller: str | None = None,
    study_name: str | None = None,
    storage: str | None = None,
    out: str | Path | None = None,
    root: str | Path = "runs",
    n_trials: int | None = 20,
    timeout: float | None = None,
    workers: int = 1,
    seed: int = 0,
    multi_objective: bool = False,
    heartbeat: int = 30,
    prune_startup: int = 5,
) -> StudySetup:
    """Validate the base config, the controller and the search space; open the study.

    Nothing runs a trial. The study folder is ``out`` or ``root/study-<study name>`` (the
    default study name is ``<config name>-<controller>``); an existing study folder of the
    same study resumes it. The study is created in the storage (or loaded, and then its base
    config, space, controller and objectives must be the same).

    Raises:
        ConfigError: a bad config, controller name or search space (names file and key).
        TuningError: bad arguments, a storage that cannot be opened, or a study that differs.
    """
    from .experiment import validate_config
    from .results import check_plain_name

    for name, value, lowest in (("--trials", n_trials, 1), ("--workers", workers, 1),
                                ("--heartbeat", heartbeat, 1), ("--seed", seed, 0),
                                ("--prune-startup", prune_startup, 0)):
        if value is not None and value < lowest:
            raise TuningError(f"{name} must be >= {lowest}, got {value}")
    # Optuna's heartbeat thread failed with an OverflowError traceback past a day's worth.
    if heartbeat is not None and heartbeat > 86400:
        raise TuningError(f"--heartbeat must be <= 86400 seconds (a day), got {heartbeat}")
    if timeout is not None and not timeout > 0:
        raise TuningError(f"--timeout must be > 0 seconds, got {timeout}")
    if study_name is not None:
        # It names the folder root/study-<name>: 'a/b' made nested folders (RunConfig.name's
        # rule, results.check_plain_name).
        try:
            check_plain_name(study_name, "--study")
        except ValueError as err:
            raise TuningError(str(err)) from None
    cpath = str(config)
    overrides = tuple(overrides)
    cfg = load_config(cpath, overrides)
    validate_config(cfg, cpath)
    spec = _controller_spec(cfg, controller, cpath)
    exp = cfg.experiment
    if not exp.tuning_seeds:
        raise ConfigError("is empty: a study needs tuning seeds (disjoint from the "
                          "evaluation seeds, docs/method.md §9)",
                          key="experiment.tuning_seeds", path=cpath)
    entries = load_space(space, cpath, overrides, spec)
    name = study_name or f"{cfg.name}-{spec.name}"
    study_dir = Path(out) if out is not None else Path(root) / f"study-{name}"
    if study_dir.exists() and not study_dir.is_dir():
        raise TuningError(f"--out {study_dir}: exists and is not a folder")
    url = storage if storage is not None else f"sqlite:///{study_dir.resolve() / 'study.db'}"
    marker = study_dir / "tuning.yaml"
    # What a run stopped before it wrote tuning.yaml leaves (Ctrl-C while the database was
    # being made): the same command takes the folder up again.
    bare = {"study.db", "study.db-journal", "study.db-wal", "study.db-shm", ".trial.lock"}
    if study_dir.is_dir() and any(study_dir.iterdir()) and not (
            storage is None and not marker.exists()
            and {p.name for p in study_dir.iterdir()
                 if not (p.name.startswith("tuning.yaml.") and p.name.endswith(".tmp"))}
            <= bare):
        if not marker.is_file():
            raise TuningError(f"--out {study_dir}: folder exists and is not a study folder; "
                              f"choose a new one")
        try:
            saved = yaml.safe_load(marker.read_text()) or {}
        except (OSError, yaml.YAMLError) as err:
            raise TuningError(f"{marker}: cannot read ({err})") from None
        # The default storage is the folder's own study.db, named by its absolute path: a
        # study folder copied or moved elsewhere holds its database all the same (it was
        # refused as another study's storage).
        own_db = (storage is None and saved.get("default_storage") is True
                  and _holds_study(study_dir / "study.db", name))
        if saved.get("study") != name or (saved.get("storage") != _redact(url)
                                          and not own_db):
            raise TuningError(
                f"--out {study_dir}: holds study {saved.get('study')!r} of storage "
                f"{saved.get('storage')!r}, not {name!r} of {_redact(url)!r}; choose another "
                f"folder (or the same --study and --storage)")
    setup = StudySetup(
        config=cpath, overrides=overrides, space_path=str(space), space=entries,
        controller=spec.name, study_name=name, storage=url, study_dir=str(study_dir),
        n_trials=n_trials, timeout=timeout, workers=workers, seed=seed,
        multi_objective=multi_objective, heartbeat=heartbeat, prune_startup=prune_startup,
        tuning_references=tuple(exp.tuning_references or exp.references),
        tuning_seeds=tuple(exp.tuning_seeds),
    )
    # A new engine for every study run (a cached one could hold a deleted SQLite file).
    _STORAGES.pop((url, heartbeat), None)
    if storage is not None:
        _open_storage(setup)  # a bad URL fails before the folder is made
    try:
        study_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise TuningError(f"--out {study_dir}: cannot make the folder "
                          f"({err.strerror or type(err).__name__})") from None
    study = _create_or_load(setup)
    _check_fingerprint(study, setup)
    text = yaml.safe_dump({
        "study": name, "storage": _redact(url), "default_storage": storage is None,
        "config": cpath, "overrides": list(overrides),
        "space": str(space), "controller": spec.name, "multi_objective": multi_objective,
    }, sort_keys=False)
    tmp = marker.with_name(f"{marker.name}.{os.getpid()}.tmp")  # never half a marker
    tmp.write_text(text)
    os.replace(tmp, marker)
    return setup


def _holds_study(db: Path, name: str) -> bool:
    """Whether the SQLite file ``db`` is an Optuna database holding study ``name`` (read
    only; any error, a missing or foreign file among them, is False)."""
    if not db.is_file():
        return False
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            row = con.execute("SELECT 1 FROM studies WHERE study_name = ?", (name,)).fetchone()
        finally:
            con.close()
    except sqlite3.Error:
        return False
    return row is not None


# One storage (SQLAlchemy engine and connection pool) per URL and process.
_STORAGES: dict[tuple[str, int], Any] = {}


def _open_storage(setup: StudySetup, fresh: bool = False) -> optuna.storages.RDBStorage:
    key = (setup.storage, setup.heartbeat)
    if not fresh and key in _STORAGES:
        return _STORAGES[key]
    storage = _new_storage(setup)
    if not fresh:
        _STORAGES[key] = storage
    return storage


def _new_storage(setup: StudySetup) -> optuna.storages.RDBStorage:
    kwargs: dict[str, Any] = {}
    if setup.storage.startswith("sqlite"):
        # Workers wait for each other's writes instead of failing on "database is locked".
        kwargs["engine_kwargs"] = {"connect_args": {"timeout": 60}}
    try:
        with _quiet_optuna():
            return _atomic_storage_class()(
                setup.storage, heartbeat_interval=setup.heartbeat,
                grace_period=3 * setup.heartbeat, **kwargs,
            )
    except Exception as err:  # noqa: BLE001 - SQLAlchemy and drivers raise many kinds
        detail = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise TuningError(f"--storage {_redact(setup.storage)}: cannot open the storage "
                          f"({type(err).__name__}: {detail})") from None


class _HeldInterrupts:
    """Where Ctrl-C waits: storage calls and Optuna's own steps, on the main thread.

    Two hangs after Ctrl-C were reproduced with a SIGINT at a random moment of
    ``study.optimize`` on SQLite with the heartbeat on:

    - a ``KeyboardInterrupt`` raised inside SQLAlchemy (a commit, a fetch, the pool's reset
      of a returned connection) can leave that connection inside a write transaction that
      nothing ends; its lock then blocks every other connection, the heartbeat thread's
      included, for the driver's 60 s timeout and again on every retry (in 2 of 2 stress
      runs, within the first 5-7 interrupted calls);
    - one raised while Optuna starts a trial's heartbeat thread leaves the thread running
      with no one to stop it, and the process never exits (once in 160 calls).

    Inside :class:`_Interrupts`, a SIGINT that arrives in a :meth:`hold` region (every
    storage call, and a worker's whole ``study.optimize``) is therefore held until the
    outermost region ends and raised then. The objective runs in :meth:`passing`, where
    SIGINT raises at once (outside its storage calls), so a Ctrl-C never waits for a trial.
    A second SIGINT while one is held raises at once (a call stuck on another process's
    lock).
    """

    depth = 0
    held: Callable[[], None] | None = None

    @classmethod
    @contextlib.contextmanager
    def hold(cls) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield  # signals reach the main thread only
            return
        cls.depth += 1
        try:
            yield
        finally:
            cls.depth -= 1
            if cls.depth == 0:
                cls.release()

    @classmethod
    @contextlib.contextmanager
    def passing(cls) -> Iterator[None]:
        saved, cls.depth = cls.depth, 0
        try:
            cls.release()
            yield
        finally:
            cls.depth = saved

    @classmethod
    def release(cls) -> None:
        """Raise the held interrupt, if any."""
        if cls.held is not None:
            held, cls.held = cls.held, None
            held()

    @classmethod
    def wrap(cls, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def call(*args: Any, **kwargs: Any) -> Any:
            with cls.hold():
                return fn(*args, **kwargs)

        return call


_ATOMIC_STORAGE: type | None = None


def _atomic_storage_class() -> type:
    """``RDBStorage`` whose every method is one step for Ctrl-C (see :class:`_HeldInterrupts`)."""
    global _ATOMIC_STORAGE
    if _ATOMIC_STORAGE is None:
        import inspect

        from optuna.storages import RDBStorage

        # Plain functions only: static and class methods keep their own binding.
        methods = {name: _HeldInterrupts.wrap(member)
                   for name in dir(RDBStorage)
                   if (name == "__init__" or not name.startswith("__"))
                   and isinstance(member := inspect.getattr_static(RDBStorage, name),
                                  types.FunctionType)}
        _ATOMIC_STORAGE = type("_AtomicRDBStorage", (RDBStorage,), methods)
    return _ATOMIC_STORAGE


@contextlib.contextmanager
def _quiet_optuna() -> Iterator[None]:
    """Silence Optuna's experimental-feature warnings (heartbeat, metric names, plots)."""
    import optuna

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        yield


def _create_or_load(setup: StudySetup) -> optuna.Study:
    import optuna

    storage = _open_storage(setup)
    try:
        with _quiet_optuna():
            study = optuna.create_study(
                storage=storage, study_name=setup.study_name, load_if_exists=True,
                directions=["minimize"] * len(setup.objective_names),
                sampler=_sampler(setup), pruner=_pruner(setup),
            )
            if list(study.metric_names or []) != setup.objective_names:
                study.set_metric_names(setup.objective_names)
    except ValueError as err:
        raise TuningError(f"study {setup.study_name!r} in {_redact(setup.storage)}: {err}"
                          ) from None
    return study


def _load(setup: StudySetup, fresh: bool = False) -> optuna.Study:
    import optuna

    with _quiet_optuna():
        return optuna.load_study(study_name=setup.study_name,
                                 storage=_open_storage(setup, fresh),
                                 sampler=_sampler(setup), pruner=_pruner(setup))


def _check_fingerprint(study: optuna.Study, setup: StudySetup) -> None:
    wanted = setup.fingerprint()
    saved = study.user_attrs.get("setup")
    if saved is None:
        study.set_user_attr("setup", wanted)
        return
    for part in ("controller", "objectives", "space", "base_config"):
        if saved.get(part) != wanted[part]:
            raise TuningError(
                f"study {setup.study_name!r} in {_redact(setup.storage)} was created with a "
                f"different {part.replace('_', ' ')}; resume it with the same config, --set, "
                f"--space, --controller and --multi-objective, or start a new --study/--out")


# --------------------------------------------------------------------------------------------
# Sampler, pruner, objective
# --------------------------------------------------------------------------------------------


def _sampler(setup: StudySetup) -> optuna.samplers.BaseSampler:
    import optuna

    class TrialSeededTPE(optuna.samplers.BaseSampler):
        """TPE re-seeded for every trial from (seed, trial number); see the module doc."""

        def __init__(self, seed: int) -> None:
            self._seed = seed
            self.last_trial: int | None = None
            self._inner = self._make(0)

        def _make(self, number: int) -> optuna.samplers.TPESampler:
            with _quiet_optuna():
                return optuna.samplers.TPESampler(
                    seed=(self._seed * 1_000_003 + number) % (2**32), constant_liar=True)

        def infer_relative_search_space(self, study: Any, trial: Any) -> Any:
            return self._inner.infer_relative_search_space(study, trial)

        def sample_relative(self, study: Any, trial: Any, search_space: Any) -> Any:
            return self._inner.sample_relative(study, trial, search_space)

        def sample_independent(self, study: Any, trial: Any, param_name: str,
                               param_distribution: Any) -> Any:
            return self._inner.sample_independent(study, trial, param_name, param_distribution)

        def before_trial(self, study: Any, trial: Any) -> None:
            self.last_trial = trial.number  # the trial this process started last
            self._inner = self._make(trial.number)
            self._inner.before_trial(study, trial)

        def after_trial(self, study: Any, trial: Any, state: Any, values: Any) -> None:
            self._inner.after_trial(study, trial, state, values)

        def reseed_rng(self) -> None:
            self._inner.reseed_rng()

    return TrialSeededTPE(setup.seed)


def _pruner(setup: StudySetup) -> optuna.pruners.BasePruner:
    import optuna

    if setup.multi_objective:
        return optuna.pruners.NopPruner()
    return optuna.pruners.MedianPruner(n_startup_trials=setup.prune_startup, n_warmup_steps=0)


def worst_and_mean_ratio(rows: Sequence[Mapping[str, Any]]) -> tuple[float, float]:
    """Worst and mean, over references and DoFs, of the mean-over-repeats-and-seeds ratio.

    ``rows`` are ``results.csv`` rows of one controller.
    """
    from .types import DOF_NAMES

    means: list[float] = []
    for ref in sorted({r["reference"] for r in rows}):
        sel = [r for r in rows if r["reference"] == ref]
        for dof in DOF_NAMES:
            means.append(sum(float(r[f"ratio_{dof}"]) for r in sel) / len(sel))
    if not means:
        raise ValueError("no episodes to score")
    if not all(math.isfinite(m) for m in means):
        raise ValueError(f"a ratio is not finite ({means}): the controller diverged or the "
                         f"noise floor is zero")
    return max(means), sum(means) / len(means)


def _trial_config(setup: StudySetup, params: Mapping[str, Any]) -> RunConfig:
    return load_config(setup.config, [*setup.overrides, *trial_overrides(params)])


def _reference_run(cfg: RunConfig, setup: StudySetup, reference: str) -> RunConfig:
    """The config of one tuning run: one controller, one reference, the tuning seeds."""
    exp = cfg.experiment
    spec = _controller_spec(cfg, setup.controller, setup.config)
    timing: dict[str, Any] = {"timing_episodes": 0}
    if setup.multi_objective:
        timing = {"timing_episodes": 1,
                  "timing_steps": exp.timing_steps if exp.timing_steps > 0 else _TIMING_STEPS}
    run = dataclasses.replace(
        exp, references=(reference,), tuning_references=(), seeds=tuple(exp.tuning_seeds),
        tuning_seeds=(), controllers=(spec,), tensorboard=False, figures=False, **timing,
    )
    return dataclasses.replace(cfg, experiment=run)


def _objective(setup: StudySetup) -> Callable[[optuna.Trial], Any]:
    import optuna

    from .experiment import RunInterrupted, run_experiment

    def evaluate(trial: optuna.Trial) -> Any:
        params = {e.key: e.suggest(trial) for e in setup.space}
        cfg = _trial_config(setup, params)
        rows: list[dict[str, Any]] = []
        worst = -math.inf
        for step, ref in enumerate(setup.tuning_references):
            try:
                with tempfile.TemporaryDirectory(prefix="i2ris-trial-") as tmp:
                    result = run_experiment(_reference_run(cfg, setup, ref), tmp)
            except RunInterrupted:
                raise KeyboardInterrupt from None
            rows.extend(result.rows)
            ref_worst, _ = worst_and_mean_ratio(result.rows)
            trial.set_user_attr(f"ratio/{ref}", ref_worst)
            # The intermediate value of step i is the worst ratio over references 0..i: it
            # only grows, and the last one is the trial's objective.
            worst = max(worst, ref_worst)
            if not setup.multi_objective:
                trial.report(worst, step)
                if trial.should_prune():
                    trial.set_user_attr("mean_ratio", worst_and_mean_ratio(rows)[1])
                    trial.set_user_attr("pruned_after", ref)
                    raise optuna.TrialPruned(f"worst ratio {worst:.4g} after {ref!r}")
        worst, mean = worst_and_mean_ratio(rows)
        trial.set_user_attr("worst_ratio", worst)
        trial.set_user_attr("mean_ratio", mean)
        if not setup.multi_objective:
            return worst
        times = sorted(float(r["ms_per_step"]) for r in rows
                       if math.isfinite(float(r["ms_per_step"])))
        if not times:
            raise ValueError("the timing run measured no step")
        half = len(times) // 2
        ms = times[half] if len(times) % 2 else 0.5 * (times[half - 1] + times[half])
        trial.set_user_attr("ms_per_step", ms)
        return worst, ms

    def objective(trial: optuna.Trial) -> Any:
        # Who runs it: a trial of a dead local worker is failed without waiting for the
        # heartbeat's grace period (see _fail_stale).
        trial.set_user_attr("worker", {"host": socket.gethostname(), "pid": os.getpid()})
        try:
            return evaluate(trial)
        except optuna.TrialPruned:
            raise
        except Exception as err:
            # Kept with the trial (study.csv) and the study goes on: the trial is FAIL.
            trial.set_user_attr("error", f"{type(err).__name__}: {err}")
            raise

    return objective


# --------------------------------------------------------------------------------------------
# Workers
# --------------------------------------------------------------------------------------------


class _TrialLock:
    """An exclusive lock file: count the trials and start one as one step (local workers)."""

    def __init__(self, path: Path) -> None:
        self._path = path
        self._fh: Any = None

    def acquire(self) -> None:
        self._fh = self._path.open("a")
        try:
            import fcntl

            fcntl.flock(self._fh.fileno(), fcntl.LOCK_EX)
        except ImportError:  # not POSIX: no local lock (the count may overshoot)
            pass

    def release(self) -> None:
        if self._fh is not None:
            fh, self._fh = self._fh, None
            fh.close()  # closing the file releases the lock


def _count(study: optuna.Study) -> tuple[int, int]:
    """(finished trials, trials counted against the budget: finished and running, but not
    those an interrupt stopped, which "run the same command to resume" must run again)."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    finished = sum(t.state in (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)
                   for t in trials)
    stopped = sum(t.state == TrialState.FAIL and t.user_attrs.get("error") == "interrupted"
                  for t in trials)
    running = sum(t.state == TrialState.RUNNING for t in trials)
    return finished, finished - stopped + running


def _best_value(study: optuna.Study) -> float | None:
    from optuna.trial import TrialState

    values = [t.values[0] for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))]
    return min(values) if values else None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # exists (another user's process) or cannot tell: assume alive
    return True


def _fail_stale(study: optuna.Study, setup: StudySetup) -> list[int]:
    """Mark the RUNNING trials of dead workers FAIL; return their numbers.

    Three cases: Optuna's heartbeat check (no heartbeat for ``3 * heartbeat`` seconds, any
    machine); a trial whose recorded worker is a dead process of this machine (at once); a
    trial that never reached its objective (its worker died between creating it and
    starting it, so it has neither a worker record nor a heartbeat) older than the grace
    period.
    """
    import datetime as dt

    import optuna
    from optuna.trial import TrialState

    before = {t.number for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))}
    if not before:
        return []
    with _quiet_optuna():
        optuna.storages.fail_stale_trials(study)
    host, now = socket.gethostname(), dt.datetime.now()
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        worker = t.user_attrs.get("worker")
        if isinstance(worker, dict):
            dead = worker.get("host") == host and not _pid_alive(int(worker.get("pid", 0)))
        else:
            started = t.datetime_start or now
            dead = (now - started).total_seconds() > 3 * setup.heartbeat
        if dead:
            with contextlib.suppress(optuna.exceptions.UpdateFinishedTrialError, ValueError,
                                     RuntimeError):
                study.tell(t.number, state=TrialState.FAIL, skip_if_finished=True)
    after = {t.number for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))}
    return sorted(before - after)


def _work(setup: StudySetup, stop_at: float | None,
          progress: Callable[[StudyProgress], None] | None, tensorboard: bool = True) -> None:
    """One worker: start trials until the budget or the deadline; KeyboardInterrupt passes.

    ``tensorboard``: log each finished trial (spawned workers leave that to the parent).
    """
    import optuna

    study = _load(setup)
    objective = _objective(setup)
    lock = _TrialLock(Path(setup.study_dir) / ".trial.lock")
    tb_root = Path(setup.study_dir) / "tensorboard"

    def after(study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        if tensorboard:
            _log_trial_tensorboard(trial, tb_root, setup)
        if progress is not None:
            progress(StudyProgress(_count(study)[0], setup.n_trials, _best_value(study)))

    with _trial_threads(setup), _Interrupts() as interrupts:
        while stop_at is None or time.time() < stop_at:
            lock.acquire()
            try:
                _fail_stale(study, setup)
                if setup.n_trials is not None and _count(study)[1] >= setup.n_trials:
                    break

                def run(trial: optuna.Trial) -> Any:
                    lock.release()  # the trial exists now: other workers may count it
                    try:
                        with _HeldInterrupts.passing():
                            return objective(trial)
                    except KeyboardInterrupt:
                        # In the objective, or held from before it and raised on entering it.
                        _mark_interrupted(setup, trial)
                        raise
                    except Exception:
                        if not interrupts.seen:
                            raise
                        # A Ctrl-C inside a storage commit surfaces as the storage's error
                        # (measured: StorageInternalError, recorded as the trial's error);
                        # it is an interrupt, and study.csv says so.
                        _mark_interrupted(setup, trial)
                        raise KeyboardInterrupt from None

                try:
                    with _quiet_optuna(), _HeldInterrupts.hold():
                        study.optimize(run, n_trials=1, catch=(Exception,), callbacks=[after])
                except optuna.exceptions.UpdateFinishedTrialError:
                    pass  # marked FAIL as stale while it ran (a starved heartbeat): go on
                except KeyboardInterrupt:
                    # Interrupted outside the objective (between creating the trial and
                    # starting it, or while telling): do not leave it RUNNING.
                    _fail_last(study, setup)
                    raise
                except Exception:
                    _fail_last(study, setup)
                    if interrupts.seen:
                        # A Ctrl-C in the middle of a storage call can surface as another
                        # error (a broken database session): it is still an interrupt.
                        raise KeyboardInterrupt from None
                    raise
                if interrupts.seen:
                    raise KeyboardInterrupt  # swallowed inside a trial: stop all the same
            finally:
                lock.release()


def _mark_interrupted(setup: StudySetup, trial: optuna.Trial) -> None:
    """Record ``error: interrupted`` on ``trial``; through a fresh connection if the study's
    session is what the interrupt broke."""
    with contextlib.suppress(Exception):
        trial.set_user_attr("error", "interrupted")
        return
    with contextlib.suppress(Exception):
        fresh = _load(setup, fresh=True)
        fresh._storage.set_trial_user_attr(trial._trial_id, "error", "interrupted")


def _fail_last(study: optuna.Study, setup: StudySetup) -> None:
    """Mark the trial this process started last FAIL if it is still RUNNING."""
    from optuna.trial import TrialState

    last = getattr(study.sampler, "last_trial", None)
    if last is None:
        return
    with contextlib.suppress(Exception):
        # A fresh connection: the study's session may be what broke.
        _load(setup, fresh=True).tell(last, state=TrialState.FAIL, skip_if_finished=True)


class _Interrupts:
    """Remembers whether SIGINT arrived while the worker ran (main thread only); the
    handler otherwise behaves as before (KeyboardInterrupt)."""

    def __init__(self) -> None:
        self.seen = False
        self._previous: Any = None

    def __enter__(self) -> _Interrupts:
        if threading.current_thread() is not threading.main_thread():
            return self
        previous = signal.getsignal(signal.SIGINT)
        if not callable(previous):
            return self  # ignored or the OS default: nothing to wrap
        self._previous = previous

        def handler(signum: int, frame: Any) -> None:
            self.seen = True
            if _HeldInterrupts.depth and _HeldInterrupts.held is None:
                _HeldInterrupts.held = lambda: previous(signum, None)
                return  # raised where the held region ends
            previous(signum, frame)

        signal.signal(signal.SIGINT, handler)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
        _HeldInterrupts.held = None  # only ever set inside a held region


@contextlib.contextmanager
def _trial_threads(setup: StudySetup) -> Iterator[None]:
    """Multi-objective trials run on ``experiment.timing_threads`` threads throughout: the
    timing runs then need no switch of the thread count, which slows small ops down for the
    rest of the process (see ``experiment.py``)."""
    import torch

    if not setup.multi_objective:
        yield
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(load_config(setup.config, setup.overrides).experiment.timing_threads)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _worker_process(setup: StudySetup, stop_at: float | None, threads: int, verbosity: int,
                    queue: Any) -> None:
    """Entry of a spawned worker: own process group (the parent forwards one Ctrl-C)."""
    import torch

    with contextlib.suppress(AttributeError, OSError):
        os.setpgrp()
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        import optuna

        optuna.logging.set_verbosity(verbosity)
        torch.set_num_threads(threads)
        _work(setup, stop_at, None, tensorboard=False)
        queue.put(("done", ""))
    except KeyboardInterrupt:
        queue.put(("interrupted", ""))
    except Exception as err:  # noqa: BLE001 - reported by the parent as one line
        queue.put(("error", f"{type(err).__name__}: {err}"))


def _run_workers(setup: StudySetup, stop_at: float | None,
                 progress: Callable[[StudyProgress], None] | None) -> None:
    """``setup.workers`` spawned processes on the study's storage; the parent reports."""
    import optuna

    ctx = multiprocessing.get_context("spawn")
    queue = ctx.SimpleQueue()
    threads = max(1, (os.cpu_count() or 1) // setup.workers)
    procs = []
    # Workers start with SIGINT ignored and then move to their own process group, so a
    # terminal's Ctrl-C reaches only this process, which forwards it once to each worker.
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        for i in range(setup.workers):
            proc = ctx.Process(target=_worker_process, name=f"tune-worker-{i}",
                               args=(setup, stop_at, threads, optuna.logging.get_verbosity(),
                                     queue))
            proc.start()
            procs.append(proc)
    finally:
        signal.signal(signal.SIGINT, previous)
    study = _load(setup)
    try:
        # Ctrl-C waits for a storage read in progress (see _HeldInterrupts): a read cut short
        # can keep its lock and stall the workers' last writes.
        with _Interrupts():
            last = -1
            while any(p.is_alive() for p in procs):
                for p in procs:
                    p.join(timeout=0.5 / len(procs))
                done = _count(study)[0]
                if done != last:
                    # One TensorBoard writer (here) for every worker's trials, as they finish.
                    for t in study.get_trials(deepcopy=False):
                        if t.state.is_finished():
                            _log_trial_tensorboard(t, Path(setup.study_dir) / "tensorboard",
                                                   setup)
                    if progress is not None:
                        progress(StudyProgress(done, setup.n_trials, _best_value(study)))
                    last = done
    except KeyboardInterrupt:
        for p in procs:
            if p.is_alive() and p.pid is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGINT)
        _join(procs, 60.0)
        raise
    reports = []
    while not queue.empty():
        reports.append(queue.get())
    errors = [msg for status, msg in reports if status == "error"]
    if errors:
        raise TuningError(f"a worker failed: {errors[0]}")
    for p in procs:
        if p.exitcode not in (0, None):
            raise TuningError(f"worker {p.name} exited with code {p.exitcode}")


def _join(procs: Sequence[Any], timeout: float) -> None:
    deadline = time.time() + timeout
    for p in procs:
        p.join(timeout=max(0.0, deadline - time.time()))
    for p in procs:
        if p.is_alive():
            p.terminate()
            p.join(timeout=5.0)


def run_study(
    setup: StudySetup,
    *,
    progress: Callable[[StudyProgress], None] | None = None,
    plots: bool = True,
) -> StudySummary:
    """Run the study's trials (in this process, or ``setup.workers`` processes), then write
    the outputs (:func:`write_outputs`).

    Args:
        setup: from :func:`prepare_study`.
        progress: called with the study's :class:`StudyProgress` after every finished trial
            (with several workers: whenever the count changes).
        plots: draw the PNG plots (never after an interrupt).

    Raises:
        StudyInterrupted: on KeyboardInterrupt, after writing the outputs of every finished
            trial (the interrupted trial is marked FAIL).
        TuningError: a worker failed outside a trial (e.g. the storage went away).
    """
    start = time.time()
    stop_at = None if setup.timeout is None else start + setup.timeout
    study = _load(setup)
    _fail_stale(study, setup)
    if progress is not None:
        progress(StudyProgress(_count(study)[0], setup.n_trials, _best_value(study)))
    interrupted = False
    try:
        if setup.workers == 1:
            _work(setup, stop_at, progress)
        else:
            _run_workers(setup, stop_at, progress)
    except KeyboardInterrupt:
        interrupted = True
    except TuningError:
        raise
    except Exception as err:  # noqa: BLE001 - e.g. the storage went away mid-study
        raise TuningError(f"study {setup.study_name!r} stopped: {type(err).__name__}: "
                          f"{err}") from err
    summary = write_outputs(setup, plots=plots and not interrupted)
    summary.wall_s = time.time() - start
    summary.interrupted = interrupted
    if interrupted:
        raise StudyInterrupted(summary)
    return summary


# --------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------


def _duration(trial: optuna.trial.FrozenTrial) -> float | None:
    if trial.datetime_start is None or trial.datetime_complete is None:
        return None
    return (trial.datetime_complete - trial.datetime_start).total_seconds()


def _log_trial_tensorboard(trial: optuna.trial.FrozenTrial, root: Path,
                           setup: StudySetup) -> None:
    """One TensorBoard run per trial: intermediate values and an hparams entry (idempotent)."""
    from .logging import TensorBoardLogger

    run = root / f"trial_{trial.number:04d}"
    if run.exists():
        return
    logger = TensorBoardLogger(run)
    try:
        for step, value in sorted(trial.intermediate_values.items()):
            logger.scalar("tuning/worst_ratio_so_far", value, step)
        metrics: dict[str, float] = {}
        if trial.values is not None:
            for name, value in zip(setup.objective_names, trial.values, strict=True):
                metrics[f"tuning/{name}"] = value
        for name in ("worst_ratio", "mean_ratio", "ms_per_step"):
            attr = trial.user_attrs.get(name)
            if isinstance(attr, float) and math.isfinite(attr):
                metrics.setdefault(f"tuning/{name}", attr)
        hparams: dict[str, Any] = dict(trial.params)
        hparams["trial.state"] = trial.state.name
        hparams["trial.number"] = trial.number
        logger.hparams(hparams, {k: v for k, v in metrics.items() if math.isfinite(v)})
        logger.flush()
    finally:
        logger.close()


def _rank_key(trial: optuna.trial.FrozenTrial) -> tuple[float, ...]:
    mean = trial.user_attrs.get("mean_ratio", math.inf)
    assert trial.values is not None
    return (*trial.values, float(mean), float(trial.number))


def _best_trial(study: optuna.Study, setup: StudySetup) -> optuna.trial.FrozenTrial | None:
    """Single objective: lowest worst ratio, ties broken by the mean ratio. Several: the
    Pareto trial with the lowest worst ratio (then the fastest)."""
    from optuna.trial import TrialState

    if setup.multi_objective:
        candidates = list(study.best_trials)
    else:
        candidates = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    candidates = [t for t in candidates if t.values is not None]
    return min(candidates, key=_rank_key) if candidates else None


def _write_csv(path: Path, study: optuna.Study, setup: StudySetup, pareto: set[int]) -> None:
    keys = [e.key for e in setup.space]
    columns = ["number", "state", *keys, *setup.objective_names]
    columns += [c for c in ("mean_ratio",) if c not in columns]
    columns += ["duration_s", "last_step", "pruned_after"]
    if setup.multi_objective:
        columns.append("pareto")
    columns.append("error")
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for t in study.get_trials(deepcopy=False):
            row: dict[str, Any] = {"number": t.number, "state": t.state.name}
            row.update({k: t.params.get(k, "") for k in keys})
            values = t.values or [None] * len(setup.objective_names)
            row.update({n: "" if v is None else v
                        for n, v in zip(setup.objective_names, values, strict=True)})
            row["mean_ratio"] = t.user_attrs.get("mean_ratio", "")
            duration = _duration(t)
            row["duration_s"] = "" if duration is None else f"{duration:.3f}"
            row["last_step"] = t.last_step if t.last_step is not None else ""
            row["pruned_after"] = t.user_attrs.get("pruned_after", "")
            if setup.multi_objective:
                row["pareto"] = t.number in pareto
            row["error"] = t.user_attrs.get("error", "")
            writer.writerow(row)
    tmp.replace(path)


def _write_best(path: Path, setup: StudySetup, trial: optuna.trial.FrozenTrial) -> None:
    cfg = _trial_config(setup, trial.params)
    assert trial.values is not None
    values = ", ".join(f"{n} {v:.6g}" for n, v in zip(setup.objective_names, trial.values,
                                                      strict=True))
    mean = trial.user_attrs.get("mean_ratio")
    header = [
        f"# Best trial {trial.number} of study {setup.study_name!r} ({values}"
        + (f", mean ratio {mean:.6g}" if isinstance(mean, float) else "") + ")",
        f"# on tuning references {list(setup.tuning_references)} and tuning seeds "
        f"{list(setup.tuning_seeds)} (docs/method.md §9), controller {setup.controller!r}.",
        f"# Base: {setup.config}" + (f" with {list(setup.overrides)}" if setup.overrides else "")
        + f"; tuned: {dict(trial.params)}.",
        "# Report it on the evaluation seeds: python eval/run.py best.yaml",
    ]
    tmp = path.with_suffix(".yaml.tmp")
    tmp.write_text("\n".join(header) + "\n" + dump_config(cfg))
    tmp.replace(path)


def _plots(study: optuna.Study, setup: StudySetup, out: Path, n_complete: int
           ) -> tuple[list[str], dict[str, str]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.visualization import matplotlib as ovm

    written: list[str] = []
    skipped: dict[str, str] = {}
    first: dict[str, Any] = {}
    if setup.multi_objective:
        first = {"target": lambda t: t.values[0], "target_name": "worst ratio"}
    jobs: list[tuple[str, Callable[[], Any], str | None]] = [
        ("optimization_history.png", lambda: ovm.plot_optimization_history(study, **first),
         None if n_complete >= 1 else "no completed trial"),
        ("param_importances.png", lambda: ovm.plot_param_importances(study, **first),
         "fewer than 2 parameters" if len(setup.space) < 2 else
         None if n_complete >= 5 else f"{n_complete} completed trials (needs 5)"),
    ]
    if setup.multi_objective:
        jobs.append(("pareto_front.png",
                     lambda: ovm.plot_pareto_front(study, target_names=["worst ratio",
                                                                        "ms per step"]),
                     None if n_complete >= 1 else "no completed trial"))
    else:
        has_steps = any(t.intermediate_values for t in study.get_trials(deepcopy=False))
        jobs.append(("intermediate_values.png", lambda: ovm.plot_intermediate_values(study),
                     None if has_steps else "no intermediate values"))
    for name, plot, reason in jobs:
        if reason is not None:
            skipped[name] = reason
            continue
        try:
            with _quiet_optuna(), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ax = plot()
                fig = (ax.flat[0] if hasattr(ax, "flat") else ax).figure
                fig.savefig(out / name, dpi=110, bbox_inches="tight")
                plt.close(fig)
            written.append(name)
        except Exception as err:  # noqa: BLE001 - a plot is optional; say why it is missing
            skipped[name] = f"{type(err).__name__}: {err}"
            plt.close("all")
    return written, skipped


def write_outputs(setup: StudySetup, *, plots: bool = True) -> StudySummary:
    """Write ``study.csv``, ``best.yaml``, ``summary.yaml``, the plots and the TensorBoard
    runs of every finished trial from the storage (all workers' trials).

    Args:
        setup: the study.
        plots: draw the PNG plots (skipped on interrupt to stop quickly).
    """
    from optuna.trial import TrialState

    out = Path(setup.study_dir)
    study = _load(setup)
    _fail_stale(study, setup)
    trials = study.get_trials(deepcopy=False)
    counts = {s.name.lower(): sum(t.state == s for t in trials)
              for s in (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL,
                        TrialState.RUNNING)}
    counts["total"] = len(trials)
    summary = StudySummary(out, setup.study_name, _redact(setup.storage), counts)
    pareto: set[int] = set()
    if setup.multi_objective and counts["complete"]:
        pareto = {t.number for t in study.best_trials}
        summary.pareto = sorted(pareto)
    _write_csv(out / "study.csv", study, setup, pareto)
    best = _best_trial(study, setup)
    if best is not None and best.values is not None:
        summary.best_number = best.number
        summary.best_values = list(best.values)
        mean = best.user_attrs.get("mean_ratio")
        summary.best_mean_ratio = float(mean) if isinstance(mean, float) else None
        summary.best_params = dict(best.params)
        summary.best_config = out / "best.yaml"
        _write_best(summary.best_config, setup, best)
    summary.first_error = next((str(t.user_attrs.get("error") or "unknown error")
                                for t in trials if t.state == TrialState.FAIL), None)
    durations = [d for t in trials if t.state == TrialState.COMPLETE
                 for d in [_duration(t)] if d is not None]
    summary.mean_trial_s = sum(durations) / len(durations) if durations else None
    for t in trials:
        if t.state.is_finished():
            _log_trial_tensorboard(t, out / "tensorboard", setup)
    if plots:
        summary.plots, summary.plots_skipped = _plots(study, setup, out, counts["complete"])
    (out / "summary.yaml").write_text(yaml.safe_dump(_summary_dict(summary, setup),
                                                     sort_keys=False))
    return summary


def _summary_dict(summary: StudySummary, setup: StudySetup) -> dict[str, Any]:
    best: dict[str, Any] | None = None
    if summary.best_number is not None:
        best = {"number": summary.best_number,
                **dict(zip(setup.objective_names, summary.best_values, strict=True)),
                "mean_ratio": summary.best_mean_ratio, "params": summary.best_params,
                "config": "best.yaml"}
    return json.loads(json.dumps({
        "study": summary.study_name,
        "storage": summary.storage,
        "controller": setup.controller,
        "objectives": setup.objective_names,
        "tuning": {"references": list(setup.tuning_references),
                   "seeds": list(setup.tuning_seeds)},
        "trials": summary.counts,
        "mean_trial_s": summary.mean_trial_s,
        "best": best,
        "pareto": summary.pareto if setup.multi_objective else None,
        "plots": summary.plots,
        "plots_skipped": summary.plots_skipped,
    }))


def evaluate_best(
    study_dir: str | Path,
    *,
    progress: Callable[[int], None] | None = None,
) -> ExperimentResult:
    """Run ``best.yaml`` as a standard evaluation run (its own ``experiment.seeds`` and
    ``references``, every controller) into ``<study_dir>/evaluation`` (``evaluation-2``, …
    when that is taken).

    Raises:
        ConfigError: no ``best.yaml`` (no completed trial) or it does not load.
        RunInterrupted: on KeyboardInterrupt, after writing every finished result.
    """
    from .experiment import run_experiment, validate_config

    study_dir = Path(study_dir)
    best = study_dir / "best.yaml"
    if not best.is_file():
        raise ConfigError("no best.yaml: the study has no completed trial yet", path=str(best))
    cfg = load_config(best)
    validate_config(cfg, best)
    run_dir = study_dir / "evaluation"
    n = 2
    while run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        run_dir = study_dir / f"evaluation-{n}"
        n += 1
    run_dir.mkdir(parents=True, exist_ok=True)
    return run_experiment(cfg, run_dir, progress=progress)
