"""RunConfig -> objects -> closed loops -> run folder (what ``eval/run.py`` calls).

The experiment of ``docs/method.md`` §8. A run folder holds ``config.yaml`` (the resolved
config), TensorBoard event files, ``results.csv`` (one row per episode, written as each
controller's batch of episodes finishes), ``results.md`` (the paper's Table I layout) and
``fig4.png``.

For every controller and evaluation seed, all references × repeats run as one batch; the
disturbance realisation of an episode depends only on (seed, batch layout), so every
controller meets the same noise (common random numbers, which makes the paired tests
meaningful). The time per control step is then measured as the paper does: one episode at
a time (B = 1) on ``timing_threads`` CPU threads; batched throughput is reported beside it.

Objects come from :mod:`i2ris_torch.factory`, rows and resuming from
:mod:`i2ris_torch.results`, the TensorBoard layout from :mod:`i2ris_torch.logging`.

A first run on an empty compile cache spends most of its time generating and building the
controllers' graphs, one after the other on one core (``docs/method.md`` §5, compile cache).
:func:`precompile` traces them in parallel worker processes first (``run_experiment(...,
compile_workers=N)``, ``eval/run.py --compile-workers``): each worker runs a few steps of one
controller at one batch size and keeps its traces on disk, where the run then loads them.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import queue
import subprocess
import sys
import tempfile
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import ConfigError, ControllerSpec, RunConfig, dump_config
from .factory import LoopParts, build_loop, build_model, build_plant, run_dtype
from .logging import Logger, NullLogger, TensorBoardLogger, final_metrics, log_episodes, run_hparams
from .metrics import timing_summary
from .models.hysteresis import HysteresisPlant
from .models.plant import I2RISPlant
from .models.rbf import RBFModel
from .results import (
    check_resume,
    check_thread_count,
    complete_rows,
    episode_rows,
    make_run_dir,
    read_results_csv,
    write_results_csv,
)
from .run_worker import PREFIX as _WORKER_PREFIX
from .sim import SimResult, simulate
from .trajectories import resolve_references
from .types import require_instance

__all__ = [
    "BatchRunner",
    "CompileJob",
    "CompileReport",
    "RunInterrupted",
    "ExperimentResult",
    "TIP_PATHS_FILE",
    "load_tip_paths",
    "save_tip_paths",
    "compile_jobs",
    "precompile",
    "precompiled",
    "run_experiment",
    "batch_processes",
    "validate_config",
    "run_device",
    "check_resume",
    "make_run_dir",
    "read_results_csv",
]

# Steps skipped at the start of a timed episode: they include one-time compilation.
_WARMUP_STEPS = 5


class RunInterrupted(Exception):
    """The run was interrupted; the run folder holds every finished controller's results."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        super().__init__(f"run interrupted; partial results kept in {run_dir}")


@dataclass
class ExperimentResult:
    """What a run produced: its folder, the rows of ``results.csv``, the closed-loop records
    of the first evaluation seed per controller, and the Table I markdown."""

    run_dir: Path
    rows: list[dict[str, Any]] = field(default_factory=list)
    sims: dict[str, SimResult] = field(default_factory=dict)
    table: str = ""
    interrupted: bool = False
    compile_reports: list[CompileReport] = field(default_factory=list)
    worker_errors: list[str] = field(default_factory=list)
    #: One line each for the caller to show: what the run could not write (e.g. a resumed
    #: run's figure without the earlier controllers' tip paths).
    notes: list[str] = field(default_factory=list)


#: Fig. 4's data in a run folder: the first seed's true tip paths ``(B, S, D)`` [deg] per
#: controller, rewritten as each finishes (``numpy.savez``: ``arr_0`` the controller names,
#: ``arr_1``... their paths in that order; names as keywords would clash with ``savez``'s
#: own arguments, a controller called ``file`` or ``allow_pickle``).
TIP_PATHS_FILE = "fig4_paths.npz"


def save_tip_paths(run_dir: str | Path, paths: Mapping[str, np.ndarray]) -> None:
    """Write :data:`TIP_PATHS_FILE` atomically (a temporary file, then a rename), so that an
    interrupt never leaves half a file."""
    target = Path(run_dir) / TIP_PATHS_FILE
    tmp = target.with_name(target.name + ".tmp")
    try:
        with tmp.open("wb") as fh:
            np.savez(fh, np.array(list(paths), dtype=str), *paths.values())
        tmp.replace(target)
    finally:
        tmp.unlink(missing_ok=True)  # an interrupt mid-write leaves no stray file


def load_tip_paths(run_dir: str | Path) -> dict[str, np.ndarray]:
    """The tip paths kept in ``run_dir`` (empty when there are none or the file is
    unreadable: the figure is then left out, the results are unaffected)."""
    path = Path(run_dir) / TIP_PATHS_FILE
    if not path.is_file():
        return {}
    try:
        with np.load(path, allow_pickle=False) as data:
            names = [str(n) for n in data["arr_0"].reshape(-1)]
            return {name: np.asarray(data[f"arr_{i + 1}"], dtype=np.float64)
                    for i, name in enumerate(names)}
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return {}


@dataclass
class _Setup:
    plant: I2RISPlant | HysteresisPlant
    model: RBFModel
    references: dict[str, np.ndarray]
    theta0: dict[str, torch.Tensor]
    dtype: torch.dtype
    device: torch.device


def _prepare(cfg: RunConfig) -> _Setup:
    exp = cfg.experiment
    device = run_device(cfg)
    dtype = run_dtype(cfg)
    plant = build_plant(cfg).to(device)
    model = build_model(cfg).to(device=device, dtype=dtype)
    refs = resolve_references(exp.references, exp.num_points, exp.custom_references)
    theta0: dict[str, torch.Tensor] = {}
    for name, pts in refs.items():
        if exp.start == "reference":
            x0 = torch.as_tensor(pts[:1], dtype=torch.float64, device=device)
            theta0[name] = plant.motor_angle_for(x0)  # (1, D)
        else:
            theta0[name] = torch.zeros(1, plant.num_dofs, dtype=torch.float64, device=device)
    return _Setup(plant, model, refs, theta0, dtype, device)


def episode_generators(seed: int, device: torch.device | str = "cpu"
                       ) -> dict[str, torch.Generator]:
    """One independent stream per source of randomness, fixed by the seed alone."""
    def g(offset: int) -> torch.Generator:
        return torch.Generator(device=device).manual_seed(seed * 1000 + offset)

    return {
        "plant_generator": g(1),
        "control_generator": g(2),
        "identifier_generator": g(3),
        "dropout_generator": g(4),
    }


def _loop(spec: ControllerSpec, cfg: RunConfig, setup: _Setup, parts: LoopParts,
          reference: torch.Tensor, theta0: torch.Tensor, seed: int,
          on_step: Callable[[int], None] | None) -> SimResult:
    """One batched closed loop of controller ``spec`` over ``reference (B, T, D)``."""
    return simulate(
        setup.plant,
        parts.controller,
        reference,
        identifier=parts.identifier,
        estimator=parts.estimator,
        target=spec.target,
        feedback=spec.feedback,
        identifier_input=spec.identifier_input,
        theta0=theta0,
        dropout_rate=cfg.experiment.dropout_rate,
        on_step=on_step,
        **episode_generators(seed, setup.device),
    )


def _time_episodes(spec: ControllerSpec, cfg: RunConfig, setup: _Setup, parts: LoopParts,
                   seed: int) -> dict[tuple[str, int], float]:
    """Median ms per control step of single episodes (B = 1) over whole episodes, as the
    paper times them. The caller sets the thread count (``timing_threads``) once."""
    exp = cfg.experiment
    out: dict[tuple[str, int], float] = {}
    for i, (name, pts) in enumerate(setup.references.items()):
        ref = torch.as_tensor(pts, dtype=setup.dtype, device=setup.device).unsqueeze(0)
        if exp.timing_steps > 0:
            ref = ref[:, : exp.timing_steps + 1]
        for rep in range(min(exp.timing_episodes, exp.repeats)):
            sim = _loop(spec, cfg, setup, parts, ref, setup.theta0[name],
                        seed + 7919 * (1 + i + rep), None)
            times = sim.solve_time[min(_WARMUP_STEPS, sim.solve_time.numel() - 1):]
            out[(name, rep)] = timing_summary(times.numpy())["median_ms"]
    return out


def _reference_batch(setup: _Setup, repeats: int) -> tuple[list[tuple[str, int]],
                                                           torch.Tensor, torch.Tensor]:
    """Layout ``[(reference, repeat)]``, references ``(B, T, D)`` and start angles ``(B, D)``."""
    names = list(setup.references)
    layout = [(n, r) for n in names for r in range(repeats)]
    lengths = {len(p) for p in setup.references.values()}
    if len(lengths) != 1:
        raise ValueError(f"experiment.references: all references of a run need the same "
                         f"number of points, got {sorted(lengths)}")
    reference = torch.stack(
        [torch.as_tensor(setup.references[n], dtype=setup.dtype) for n, _ in layout]
    ).to(setup.device)
    theta0 = torch.cat([setup.theta0[n] for n, _ in layout])
    return layout, reference, theta0


class BatchRunner:
    """The batched closed loops of one config, one (controller, seed) at a time.

    Each call runs every reference × repeat of ``cfg.experiment`` as one batch of controller
    ``experiment.controllers[index]`` on evaluation seed ``seed``. The plant, model and
    references are prepared once; each controller's parts are built at its first call and
    reused (every loop resets them). The result depends only on (controller, seed), so it is
    the same in any process and in any order (:func:`run_experiment` with
    ``batch_processes > 1`` hands jobs to ``python -m i2ris_torch.run_worker`` processes
    that hold one of these each).
    """

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.setup = _prepare(cfg)
        self.layout, self.reference, self.theta0 = _reference_batch(self.setup,
                                                                    cfg.experiment.repeats)
        self.parts: dict[int, LoopParts] = {}

    def loop_parts(self, index: int) -> LoopParts:
        """Controller, model, identifier and estimator of controller ``index`` (built once)."""
        if index not in self.parts:
            spec = self.cfg.experiment.controllers[index]
            self.parts[index] = build_loop(spec, self.cfg, self.setup.model, self.setup.device,
                                           self.setup.dtype)
        return self.parts[index]

    def run(self, index: int, seed: int,
            on_step: Callable[[int], None] | None = None) -> SimResult:
        """The batched loop of controller ``index`` on ``seed``; ``on_step(k)`` after step k."""
        spec = self.cfg.experiment.controllers[index]
        return _loop(spec, self.cfg, self.setup, self.loop_parts(index), self.reference,
                     self.theta0, seed, on_step)

    @staticmethod
    def pack(sim: SimResult) -> dict[str, torch.Tensor]:
        """``sim``'s tensors by field name (what ``torch.save`` writes; :meth:`unpack`)."""
        return {f.name: getattr(sim, f.name) for f in fields(sim)}

    @staticmethod
    def unpack(path: str | Path) -> SimResult:
        """The :class:`SimResult` that :meth:`pack` saved to ``path``."""
        data = torch.load(path, map_location="cpu", weights_only=True)
        return SimResult(**data)


def batch_processes(cfg: RunConfig, cores: int) -> int:
    """Processes for the batched runs of ``cfg`` on ``cores`` CPU cores (``eval/run.py``'s
    ``--batch-processes auto``): as many as the cores hold at ``experiment.threads`` threads
    each (0: torch's current count), at most one per (controller, seed) batch; one on a GPU,
    where a batch already runs in parallel on the device."""
    exp = cfg.experiment
    if torch.device(exp.device).type != "cpu":
        return 1
    per = exp.threads if exp.threads > 0 else torch.get_num_threads()
    return max(1, min(cores // max(per, 1), len(exp.controllers) * len(exp.seeds)))


class _BatchPool:
    """Worker processes that take (controller index, seed index) batches from a shared queue.

    One thread per worker feeds it jobs and reads its answers; the results (or the error,
    for the caller to rerun the job itself) arrive on ``results``. Control steps the workers
    report are counted and handed to the caller's progress callback from the main thread
    (:meth:`take_steps`), so the callback never runs on another thread.
    """

    def __init__(self, cfg: RunConfig, workers: int, threads: int, jobs: queue.Queue[Any],
                 folder: Path) -> None:
        import threading

        self.jobs = jobs
        self.seeds = list(cfg.experiment.seeds)
        self.results: queue.Queue[tuple[tuple[int, int], Path | None, str | None]] = (
            queue.Queue())
        self.folder = folder
        self._lock = threading.Lock()
        self._steps = 0
        self._procs: list[subprocess.Popen[str]] = []
        config = folder / "config.pkl"
        config.write_bytes(pickle.dumps(cfg))
        self._threads = []
        for i in range(workers):
            try:
                with (folder / f"worker{i}.log").open("w") as log:
                    proc = subprocess.Popen(
                        [*RUN_WORKER_COMMAND, str(config), str(threads)],
                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True,
                        bufsize=1)
            except OSError:
                if not self._procs:
                    raise
                break  # fewer workers: those that started serve the queue
            self._procs.append(proc)
            thread = threading.Thread(target=self._serve, args=(i, proc), daemon=True)
            self._threads.append(thread)
            thread.start()

    def alive(self) -> bool:
        """Whether a worker thread still serves jobs."""
        return any(t.is_alive() for t in self._threads)

    def take_steps(self) -> int:
        """Control steps the workers finished since the last call."""
        with self._lock:
            n, self._steps = self._steps, 0
        return n

    def _serve(self, i: int, proc: subprocess.Popen[str]) -> None:
        assert proc.stdin is not None and proc.stdout is not None
        try:
            while True:
                try:
                    job = self.jobs.get_nowait()
                except queue.Empty:
                    break
                path = self.folder / f"batch-{job[0]}-{job[1]}.pt"
                error: str | None = None
                try:
                    proc.stdin.write(f"{job[0]} {self.seeds[job[1]]} {path}\n")
                    proc.stdin.flush()
                    error = "no answer"
                    for raw in proc.stdout:
                        line = raw[raw.rfind(_WORKER_PREFIX):] if _WORKER_PREFIX in raw else ""
                        if line == f"{_WORKER_PREFIX}step\n":
                            with self._lock:
                                self._steps += 1
                        elif line.startswith(f"{_WORKER_PREFIX}ok"):
                            error = None
                            break
                        elif line.startswith(f"{_WORKER_PREFIX}error "):
                            error = line.removeprefix(f"{_WORKER_PREFIX}error ").strip()
                            break
                except Exception as err:  # noqa: BLE001 - the job goes back to the caller
                    error = f"{type(err).__name__}: {err}"
                    try:
                        proc.wait(timeout=5)
                    except subprocess.TimeoutExpired:
                        pass
                if error is not None and (error == "no answer" or proc.poll() is not None):
                    error = (f"worker exited with code {proc.wait()}"
                             f"{_last_log_line(self.folder / f'worker{i}.log')}")
                self.results.put((job, None if error else path, error))
                if error is not None and proc.poll() is not None:
                    break  # a dead worker takes no more jobs; the caller runs them
        finally:
            try:
                proc.stdin.close()
            except OSError:
                pass

    def close(self, terminate: bool) -> None:
        """Wait for the workers (``terminate``: stop them first)."""
        for proc in self._procs:
            if terminate and proc.poll() is None:
                proc.terminate()
        for proc in self._procs:
            try:
                proc.wait(timeout=None if not terminate else 30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for thread in self._threads:
            thread.join(timeout=5)


def _last_log_line(log: Path) -> str:
    """``": <last non-empty line of log>"`` (a worker's last words), or ``""``."""
    try:
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return f": {lines[-1].strip()[:300]}" if lines else ""


#: How :func:`run_experiment` starts a batch worker (arguments CONFIG.pkl THREADS follow).
RUN_WORKER_COMMAND: tuple[str, ...] = (sys.executable, "-m", "i2ris_torch.run_worker")


# ------------------------------------------------------------------------------------------
# Parallel precompilation (docs/method.md §5, compile cache)
# ------------------------------------------------------------------------------------------

#: Control steps a precompile worker runs per job: the first step calls every graph of a
#: control step (MPPI's step; the MPC's start, first iteration block and finish), the later
#: ones those that only appear once a warm start exists.
PRECOMPILE_STEPS = 3


@dataclass(frozen=True)
class CompileJob:
    """One controller's compiled graphs at one batch size, called as a run calls them.

    Attributes:
        controller: the :class:`~i2ris_torch.config.ControllerSpec` name.
        batch: episodes per call: references × repeats (the batched runs) or 1 (timing).
        threads: torch's CPU threads during the calls (every kept trace is keyed on it).
    """

    controller: str
    batch: int
    threads: int


@dataclass(frozen=True)
class CompileReport:
    """What one job of :func:`precompile` did.

    Attributes:
        job: the job.
        seconds: wall time of the job in its worker (NaN when it failed to start).
        error: ``"Type: message"`` of the exception that stopped it, ``None`` when it
            finished. A failed job costs only its time: the run then compiles those graphs
            itself, as it would without precompilation.
    """

    job: CompileJob
    seconds: float
    error: str | None = None


def compile_jobs(cfg: RunConfig) -> list[CompileJob]:
    """The graphs a run of ``cfg`` compiles, as independent jobs, the longest first.

    Per controller whose config compiles (``mppi.compile`` / ``mpc.compile`` with the spec's
    overrides): its batched runs (references × repeats episodes per call, on
    ``experiment.threads`` threads, else the current count) and, with timing episodes, its
    single-episode timing runs (on ``timing_threads``). Every seed calls the same graphs.
    A controller with the same type, model, target and (overridden) settings as an earlier
    one makes no jobs of its own: it calls the same graphs. Gradient-MPC jobs come first
    (their three graphs took 2-4x as long to generate as an MPPI step's), then larger
    batches. Nothing is handed over, so there are no jobs, with the
    trace cache off (``I2RIS_TORCH_PRECOMPILE=0``) or for ``compile_mode: reduce-overhead``
    (CUDA graphs are recorded per process).
    """
    from .control.compiled import PRECOMPILE_ENV
    from .factory import _with_overrides

    if os.environ.get(PRECOMPILE_ENV, "1").strip() == "0":
        return []
    exp = cfg.experiment
    batch_threads = exp.threads if exp.threads > 0 else torch.get_num_threads()
    refs = resolve_references(exp.references, exp.num_points, exp.custom_references)
    episodes = len(refs) * exp.repeats
    jobs: list[CompileJob] = []
    mpc_first: dict[CompileJob, bool] = {}
    seen: set[str] = set()
    for spec in exp.controllers:
        base = cfg.mppi if spec.type == "mppi" else cfg.mpc
        ctrl = _with_overrides(base, dict(spec.overrides))
        if not ctrl.compile or ctrl.compile_mode == "reduce-overhead":
            continue
        # The graphs depend on the controller's settings, its model and the target's shape,
        # not on what the loop feeds back: a controller equal in those calls the graphs of
        # an earlier one, which the run then loads (paper.yaml's MPPI and MPPI+estimate).
        same = repr((spec.type, spec.model, spec.target, ctrl))
        if same in seen:
            continue
        seen.add(same)
        wanted = [CompileJob(spec.name, episodes, batch_threads)]
        if exp.timing_episodes > 0:
            wanted.append(CompileJob(spec.name, 1, exp.timing_threads))
        for job in wanted:
            if job not in mpc_first:
                mpc_first[job] = spec.type == "mpc"
                jobs.append(job)
    return sorted(jobs, key=lambda j: (not mpc_first[j], -j.batch))


def _compile_job(cfg: RunConfig, job: CompileJob, steps: int) -> float:
    """Run ``steps`` control steps of ``job`` in this (worker) process; wall seconds."""
    start = time.perf_counter()
    torch.set_num_threads(job.threads)
    names = [s.name for s in cfg.experiment.controllers]
    if job.controller not in names:
        raise ValueError(f"precompile: no controller named {job.controller!r} in "
                         "experiment.controllers")
    index = names.index(job.controller)
    runner = BatchRunner(cfg)
    reference = runner.reference[: job.batch, : steps + 1].contiguous()
    _loop(cfg.experiment.controllers[index], cfg, runner.setup, runner.loop_parts(index),
          reference, runner.theta0[: job.batch], cfg.experiment.seeds[0], None)
    return time.perf_counter() - start


def _marker(cfg: RunConfig, jobs: Sequence[CompileJob]) -> Path:
    """File that says the jobs of ``cfg`` were precompiled with this package, torch and CPU."""
    from torch.backends import cpu as backends_cpu

    from .control.compiled import _package_hash, precompile_cache_dir

    h = hashlib.sha256()
    for part in (dump_config(cfg), repr(list(jobs)), _package_hash(), torch.__version__,
                 backends_cpu.get_cpu_capability()):
        h.update(part.encode())
        h.update(b"\0")
    return precompile_cache_dir() / f"experiment-{h.hexdigest()[:24]}.done"


def precompiled(cfg: RunConfig) -> bool:
    """True when :func:`precompile` finished every job of ``cfg`` with this package's sources,
    this torch and this CPU, and its marker is still in the cache folder (clearing the
    compile cache clears it too). ``eval/run.py`` precompiles by default when this is False."""
    try:
        return _marker(cfg, compile_jobs(cfg)).is_file()
    except (OSError, ValueError):
        return False


def precompile(
    cfg: RunConfig,
    workers: int,
    jobs: Sequence[CompileJob] | None = None,
    steps: int = PRECOMPILE_STEPS,
) -> list[CompileReport]:
    """Trace and build the compiled graphs of a run in ``workers`` parallel processes.

    Inductor generates and builds one graph at a time, in the calling process, on one core;
    on an empty cache that is most of a first run (``docs/method.md`` §5, parallel
    precompilation). Here each job (:func:`compile_jobs`) runs ``steps`` control steps of one
    controller at one batch size in a fresh Python process
    (``python -m i2ris_torch.precompile_worker``, the current interpreter and environment);
    its traces go to the kept-trace folder
    (:func:`~i2ris_torch.control.compiled.precompile_cache_dir`) and inductor's cache, where
    the run loads them. The run's numbers do not change: a loaded trace is the graph the run
    would have traced. A job that fails is reported, not raised; the run then compiles its
    graphs itself. After every job of ``cfg`` (``jobs=None``) finished, a marker is written
    for :func:`precompiled`.

    Args:
        cfg: the resolved run config.
        workers: processes at once (at least 1; more than the jobs are not started).
        jobs: default :func:`compile_jobs` of ``cfg``.
        steps: control steps per job.

    Returns:
        one :class:`CompileReport` per job, in the order of ``jobs``.

    Raises:
        ValueError: ``workers`` or ``steps`` below 1.
        KeyboardInterrupt: after stopping every worker (they get the same Ctrl-C).
    """
    if workers < 1:
        raise ValueError(f"precompile: workers must be at least 1, got {workers}")
    if steps < 1:
        raise ValueError(f"precompile: steps must be at least 1, got {steps}")
    todo = compile_jobs(cfg) if jobs is None else list(jobs)
    if not todo:
        return []
    done: dict[int, CompileReport] = {}
    with tempfile.TemporaryDirectory(prefix="i2ris_precompile_") as tmp:
        folder = Path(tmp)
        (folder / "config.pkl").write_bytes(pickle.dumps(cfg))
        running: dict[int, subprocess.Popen[bytes]] = {}
        queue = list(range(len(todo)))
        try:
            while queue or running:
                while queue and len(running) < workers:
                    i = queue.pop(0)
                    job = todo[i]
                    with (folder / f"{i}.log").open("wb") as log:
                        running[i] = subprocess.Popen(
                            [sys.executable, "-m", "i2ris_torch.precompile_worker",
                             str(folder / "config.pkl"), job.controller, str(job.batch),
                             str(job.threads), str(steps), str(folder / f"{i}.json")],
                            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
                for i, proc in list(running.items()):
                    if proc.poll() is None:
                        continue
                    del running[i]
                    done[i] = _job_report(todo[i], proc.returncode, folder / f"{i}.json",
                                          folder / f"{i}.log")
                if running:
                    time.sleep(0.2)
        except BaseException:
            for proc in running.values():
                proc.terminate()
            for proc in running.values():
                proc.wait()
            raise
    reports = [done[i] for i in range(len(todo))]
    if jobs is None and all(r.error is None for r in reports):
        try:
            marker = _marker(cfg, todo)
            marker.parent.mkdir(parents=True, exist_ok=True)
            marker.write_text("".join(f"{r.job} {r.seconds:.1f} s\n" for r in reports))
        except OSError:
            pass  # only the next run's check is lost
    return reports


def _job_report(job: CompileJob, code: int, result: Path, log: Path) -> CompileReport:
    """The report of a finished worker from its result file, else from its exit code and the
    last line it printed."""
    try:
        out = json.loads(result.read_text())
        seconds = math.nan if out["seconds"] is None else float(out["seconds"])
        return CompileReport(job, seconds, out.get("error"))
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return CompileReport(job, math.nan, f"worker exited with code {code}{_last_log_line(log)}")


def run_experiment(
    cfg: RunConfig,
    run_dir: str | Path,
    *,
    logger: Logger | None = None,
    progress: Callable[[int], None] | None = None,
    resume: bool = False,
    compile_workers: int = 0,
    batch_processes: int = 1,
) -> ExperimentResult:
    """Run every controller of ``cfg.experiment`` on every evaluation seed; write the folder.

    Args:
        cfg: the resolved run config.
        run_dir: an existing (empty) folder, see :func:`make_run_dir`; with ``resume`` an
            earlier run folder of the same config (see :func:`check_resume`).
        logger: where TensorBoard data goes; default a TensorBoard logger in ``run_dir``
            when ``cfg.experiment.tensorboard`` is on, else nothing.
        progress: called with the number of control steps just finished (from the calling
            thread only).
        resume: keep the rows of every (controller, seed) whose episodes are all in
            ``results.csv`` and run only the others (results equal a run from scratch: each
            controller's random streams depend only on the seed). ``fig4.png`` is drawn
            from the tip paths kept in the folder (:data:`TIP_PATHS_FILE`) for the kept
            controllers; where a folder has none, the figure is left out and
            ``ExperimentResult.notes`` says so.
        compile_workers: first trace the run's graphs in this many processes
            (:func:`precompile`); 0: none.
        batch_processes: processes that run the (controller, seed) batches at once, this
            one included (see :func:`batch_processes`); 1: one after another here. The
            numbers do not change (each batch depends only on its controller and seed); the
            batched time column is then measured with the other batches running beside it.
            A batch whose worker fails runs here instead (``worker_errors`` says why). The
            single-episode timing runs always run here, alone, after every batch.

    Raises:
        ConfigError: ``resume`` and the folder's ``config.yaml`` differs from ``cfg``.
        RunInterrupted: on KeyboardInterrupt, after writing every finished result.
        ValueError: ``batch_processes`` below 1, ``run_dir`` not a folder, or (without
            ``resume``) a folder that already holds a ``results.csv``.
    """
    from .report import fig4, results_markdown

    require_instance("cfg", cfg, RunConfig, hint=" (i2ris_torch.config.load_config)")
    if batch_processes < 1:
        raise ValueError(f"batch_processes must be at least 1, got {batch_processes}")
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        # Before: FileNotFoundError on config.yaml, naming neither the argument nor the fix.
        raise ValueError(f"run_dir {str(run_dir)!r} is not a folder; make one with "
                         f"i2ris_torch.results.make_run_dir(root, cfg.name)")
    if not resume and (run_dir / "results.csv").exists():
        # Written over, the earlier run's finished results were lost without a word.
        raise ValueError(f"run_dir {str(run_dir)!r} already holds a run (results.csv): pass "
                         f"resume=True to finish it, or make a new folder with "
                         f"i2ris_torch.results.make_run_dir(root, cfg.name)")
    exp = cfg.experiment
    previous = check_resume(cfg, run_dir) if resume else []
    if not resume:
        (run_dir / "config.yaml").write_text(dump_config(cfg))
    if logger is None:
        logger = TensorBoardLogger(run_dir) if exp.tensorboard else NullLogger()
    result = ExperimentResult(run_dir)
    csv_path = run_dir / "results.csv"
    runner: BatchRunner | None = None
    threads = torch.get_num_threads()
    # Batches in the order of the config: controllers, then seeds (the rows' order).
    order = [(ci, si) for ci in range(len(exp.controllers)) for si in range(len(exp.seeds))]
    finished: dict[tuple[int, int], list[dict[str, Any]]] = {}
    pool: _BatchPool | None = None
    tmp: tempfile.TemporaryDirectory[str] | None = None

    # Fig. 4's true tip paths of the first seed, per controller in the config's order: kept
    # in the run folder as they finish, so that a resumed run draws the figure too.
    paths = load_tip_paths(run_dir) if resume else {}

    def csv_rows() -> list[dict[str, Any]]:
        """results.csv's rows in the config's order: each finished batch's, and for a batch
        not (yet) run again in a resumed run its earlier rows as they were (an interrupted
        resume wrote the file without them, and they were lost)."""
        out: list[dict[str, Any]] = []
        for j in order:
            if j in finished:
                out += finished[j]
            else:
                name, seed = exp.controllers[j[0]].name, exp.seeds[j[1]]
                out += [r for r in previous if r["controller"] == name and r["seed"] == seed]
        return out

    def finish(job: tuple[int, int], sim: SimResult) -> None:
        assert runner is not None
        spec, seed = exp.controllers[job[0]], exp.seeds[job[1]]
        steps = sim.solve_time.numel()
        batched_us = (float(sim.solve_time[min(_WARMUP_STEPS, steps - 1):].median())
                      * 1e6 / len(runner.layout))
        finished[job] = episode_rows(spec.name, sim, runner.layout, seed, batched_us)
        if job[1] == 0 and exp.figures:
            # Before the rows: a resumed run keeps these episodes only if their paths are in.
            paths[spec.name] = sim.state.detach().to("cpu", torch.float64).numpy()
            save_tip_paths(run_dir, paths)
        # results.csv grows as each batch finishes, its rows always in the config's order.
        result.rows = [r for j in order if j in finished for r in finished[j]]
        write_results_csv(csv_path, csv_rows())
        if job[1] == 0:
            result.sims[spec.name] = sim
            log_episodes(logger, spec.name, sim, runner.layout, runner.reference)
            logger.flush()

    def flush_steps() -> None:
        if progress is not None and pool is not None:
            n = pool.take_steps()
            if n:
                progress(n)

    def tick(_k: int) -> None:
        if progress is not None:
            progress(1 + (pool.take_steps() if pool is not None else 0))

    def drain(block: bool, rerun: bool = True) -> None:
        """Finish the batches the workers delivered (one when ``block``: waits for it); run
        those they failed here (``rerun``)."""
        while pool is not None and runner is not None:
            try:
                job, path, error = (pool.results.get(timeout=0.2) if block
                                    else pool.results.get_nowait())
            except queue.Empty:
                flush_steps()
                return
            flush_steps()
            sim: SimResult | None = None
            if path is not None:
                try:
                    sim = BatchRunner.unpack(path)
                except (OSError, RuntimeError, TypeError, ValueError, pickle.PickleError) as err:
                    error = f"{type(err).__name__}: {err}"
            if sim is None:
                name = exp.controllers[job[0]].name
                result.worker_errors.append(f"{name}, seed {exp.seeds[job[1]]}: {error}")
                if not rerun:
                    continue
                sim = runner.run(job[0], exp.seeds[job[1]], tick)
            finish(job, sim)
            if block:
                return

    try:
        if compile_workers > 0:
            result.compile_reports = precompile(cfg, compile_workers)
        if exp.threads > 0 and exp.threads != threads:
            torch.set_num_threads(exp.threads)
        runner = BatchRunner(cfg)
        for job in order:
            spec, seed = exp.controllers[job[0]], exp.seeds[job[1]]
            kept = complete_rows(previous, spec.name, seed, runner.layout, exp)
            if kept is not None:
                # Resumed run: these episodes all finished before; keep them.
                finished[job] = kept
                if progress is not None:
                    progress(runner.reference.shape[1] - 1)
        result.rows = [r for j in order if j in finished for r in finished[j]]
        todo = [job for job in order if job not in finished]
        jobs: queue.Queue[tuple[int, int]] = queue.Queue()
        for job in todo:
            jobs.put(job)
        workers = min(batch_processes, len(todo)) - 1
        if workers > 0:
            tmp = tempfile.TemporaryDirectory(prefix="i2ris_batches_")
            try:
                pool = _BatchPool(cfg, workers, torch.get_num_threads(), jobs, Path(tmp.name))
            except (OSError, pickle.PickleError, ValueError) as err:
                # No worker could start (or the config does not pickle): run them all here.
                result.worker_errors.append(f"workers did not start: {type(err).__name__}: "
                                            f"{err}")

        while True:  # this process takes batches from the queue like the workers
            try:
                job = jobs.get_nowait()
            except queue.Empty:
                break
            finish(job, runner.run(job[0], exp.seeds[job[1]], tick))
            drain(block=False)
        while pool is not None and any(j not in finished for j in todo):
            if not pool.alive() and pool.results.empty():
                # Every worker ended without answering for these: run them here.
                for job in [j for j in todo if j not in finished]:
                    finish(job, runner.run(job[0], exp.seeds[job[1]], tick))
                break
            drain(block=True)
        if pool is not None:
            pool.close(terminate=False)
            flush_steps()
        # Timing runs last and on timing_threads threads, set once: switching the thread
        # count back and forth slows small ops down for the rest of the process.
        timed = [(exp.controllers[ci], runner.loop_parts(ci), finished[(ci, 0)])
                 for ci in range(len(exp.controllers)) if (ci, 0) in todo]
        if exp.timing_episodes > 0 and timed:
            _run_timing(cfg, runner.setup, timed, csv_path, result.rows)
    except KeyboardInterrupt:
        result.interrupted = True
        if pool is not None:
            pool.close(terminate=True)
            try:
                drain(block=False, rerun=False)  # batches the workers finished before the stop
            except KeyboardInterrupt:
                pass
    finally:
        if pool is not None:
            pool.close(terminate=True)
        if tmp is not None:
            tmp.cleanup()
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        rows = csv_rows()
        if rows:
            write_results_csv(csv_path, rows)
    result.table = results_markdown(cfg, result.rows, interrupted=result.interrupted)
    (run_dir / "results.md").write_text(result.table)
    shape = (None if runner is None
             else (len(runner.layout), runner.reference.shape[1] - 1, runner.reference.shape[2]))
    drawn = {spec.name: paths[spec.name] for spec in exp.controllers
             if spec.name in paths and paths[spec.name].shape == shape}
    if runner is not None and exp.figures and not result.interrupted:
        if len(drawn) < len(exp.controllers):
            missing = [spec.name for spec in exp.controllers if spec.name not in drawn]
            result.notes.append(f"fig4.png not drawn: no usable tip paths of "
                                f"{', '.join(missing)} in {TIP_PATHS_FILE} (missing, "
                                f"unreadable or of another shape); run the config afresh "
                                f"for the figure")
    if runner is not None and len(drawn) == len(exp.controllers) and exp.figures \
            and not result.interrupted:
        fig = fig4(runner.setup.references, drawn, runner.layout)
        fig.savefig(run_dir / "fig4.png", dpi=120, bbox_inches="tight")
        logger.figure("figures/fig4", fig)
        import matplotlib.pyplot as plt

        plt.close(fig)
    if result.rows and not result.interrupted:
        logger.hparams(run_hparams(cfg), final_metrics(result.rows))
    logger.flush()
    logger.close()
    if result.interrupted:
        raise RunInterrupted(run_dir)
    return result


def _run_timing(cfg: RunConfig, setup: _Setup,
                timed: list[tuple[ControllerSpec, LoopParts, list[dict[str, Any]]]],
                csv_path: Path, all_rows: list[dict[str, Any]]) -> None:
    """Fill ``ms_per_step`` of the first seed's rows from single-episode timing runs."""
    exp = cfg.experiment
    threads = torch.get_num_threads()
    if threads != exp.timing_threads:
        torch.set_num_threads(exp.timing_threads)
    try:
        for spec, parts, rows in timed:
            timing = _time_episodes(spec, cfg, setup, parts, exp.seeds[0])
            for row in rows:
                row["ms_per_step"] = timing.get((row["reference"], row["repeat"]), float("nan"))
            write_results_csv(csv_path, all_rows)
    finally:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)


def run_device(cfg: RunConfig, path: str | None = None) -> torch.device:
    """``experiment.device`` as a torch device that this machine has.

    Raises:
        ConfigError: naming ``path`` and the key, for a name torch does not know or a device
            this machine lacks (e.g. ``cuda`` without a GPU or CUDA build).
    """
    name = cfg.experiment.device
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise ConfigError(f"torch knows no device {name!r} (e.g. 'cpu', 'cuda', 'cuda:1')",
                          key="experiment.device", path=path) from None
    if device.type == "cpu":
        return device
    module = getattr(torch, device.type, None)
    available = getattr(module, "is_available", None)
    count = getattr(module, "device_count", None)
    if available is None or not available():
        raise ConfigError(f"{name!r} is not available on this machine (torch "
                          f"{torch.__version__} sees no {device.type} device)",
                          key="experiment.device", path=path)
    if device.index is not None and count is not None and device.index >= count():
        raise ConfigError(f"{name!r}: this machine has {count()} {device.type} device(s)",
                          key="experiment.device", path=path)
    return device


def validate_config(cfg: RunConfig, path: str | Path | None = None) -> None:
    """Checks the YAML loader cannot make alone: every reference resolves (built-in name,
    custom key or CSV file) and all have one length. Cheap: call before making a run folder.

    Raises:
        ConfigError: naming ``path`` (the config file, if given) and the references key.
    """
    require_instance("cfg", cfg, RunConfig, hint=" (i2ris_torch.config.load_config)")
    exp = cfg.experiment
    where = None if path is None else str(path)
    run_device(cfg, where)
    for key, threads in (("experiment.threads", exp.threads),
                         ("experiment.timing_threads", exp.timing_threads)):
        try:
            check_thread_count(threads, "")
        except ValueError as err:
            raise ConfigError(str(err).strip(), key=key, path=where) from None
    if cfg.noise.process_coeff == 0.0:
        raise ConfigError("must be > 0 for an evaluation run: every ratio divides by the noise "
                          "floor sqrt(mean Q_k), which is 0 without process noise",
                          key="noise.process_coeff", path=where)
    for key, names in (("experiment.references", exp.references),
                       ("experiment.tuning_references", exp.tuning_references)):
        if not names:
            continue
        try:
            refs = resolve_references(names, exp.num_points, exp.custom_references)
        except (ValueError, TypeError, OSError) as err:
            raise ConfigError(str(err), key=key, path=where) from None
        lengths = {len(p) for p in refs.values()}
        if len(lengths) > 1:
            raise ConfigError(f"all references of a run need the same number of points, got "
                              f"{sorted(lengths)}", key=key, path=where)
