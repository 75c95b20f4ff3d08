"""Run an evaluation config: ``python eval/run.py CONFIG [--set key=value ...] [--out DIR]``.

Writes a new run folder (config.yaml, TensorBoard events, results.csv, results.md, fig4.png).
``--resume DIR`` continues an interrupted run in its folder: the resolved config (CONFIG or, if
omitted, DIR/config.yaml, plus ``--set``) must equal DIR/config.yaml; controllers whose
episodes are all in results.csv are kept, the others run. Without it every run is a restart
in a new folder.
``--compile-workers N`` first compiles the run's graphs in N parallel processes
(``i2ris_torch.experiment.precompile``; same results, a faster first run). The default,
``auto``, does so with one process per CPU core (at most one per job) when this config's graphs
were not precompiled with this package, torch and CPU before, and not at all on one core.
``--batch-processes N`` runs the (controller, seed) batches in N processes at once, this one
included (same results; the default, ``auto``, is one per core, at most one per batch;
1: one after another). The single-episode timing runs always run alone, after them.
Exit codes: 0 success, 2 bad input (one line on stderr; ``--debug`` shows the traceback),
1 another failure such as running out of memory (one line; finished results kept),
130 interrupted (finished results kept).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import time
import traceback
from pathlib import Path


def _cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", nargs="?", default=None,
                        help="YAML run config, e.g. configs/paper.yaml (with --resume: "
                             "default DIR/config.yaml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="dotted override, e.g. mppi.num_samples=64")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--out", default=None, help="run folder (must be new or empty)")
    where.add_argument("--resume", default=None, metavar="DIR",
                       help="continue the run in DIR (same config), skipping finished work")
    parser.add_argument("--root", default="runs", help="where new run folders go (default runs/)")
    parser.add_argument("--compile-workers", default="auto", metavar="N",
                        help="processes that compile the graphs before the run (0: none; "
                             "default auto: one per core on a first run)")
    parser.add_argument("--batch-processes", default="auto", metavar="N",
                        help="processes that run the batched episodes at once (1: one after "
                             "another; default auto: one per core)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    args = parser.parse_args(argv)
    if args.config is None and args.resume is None:
        parser.error("the config is required (or --resume DIR)")

    # A run started from a shell or job that ignores SIGINT inherits that; install our own
    # handler so Ctrl-C always stops cleanly with the finished results written.
    signal.signal(signal.SIGINT, signal.default_int_handler)

    try:
        from i2ris_torch.config import ConfigError, load_config
        from i2ris_torch.experiment import (
            RunInterrupted,
            batch_processes,
            check_resume,
            compile_jobs,
            make_run_dir,
            precompile,
            precompiled,
            run_experiment,
            validate_config,
        )
    except KeyboardInterrupt:
        print("interrupted before the run started", file=sys.stderr)
        return 130

    workers_arg = str(args.compile_workers).strip()
    if workers_arg != "auto" and not (workers_arg.isdigit()):
        print(f"error: --compile-workers must be a whole number >= 0 or auto, got "
              f"{args.compile_workers!r}", file=sys.stderr)
        return 2
    procs_arg = str(args.batch_processes).strip()
    if procs_arg != "auto" and not (procs_arg.isdigit() and int(procs_arg) >= 1):
        print(f"error: --batch-processes must be a whole number >= 1 or auto, got "
              f"{args.batch_processes!r}", file=sys.stderr)
        return 2
    try:
        if args.resume is not None:
            config = args.config if args.config is not None else Path(args.resume) / "config.yaml"
            cfg = load_config(config, args.overrides)
            validate_config(cfg, config)
            check_resume(cfg, args.resume)
            run_dir = Path(args.resume)
        else:
            cfg = load_config(args.config, args.overrides)
            validate_config(cfg, args.config)
            run_dir = make_run_dir(args.root, cfg.name, args.out)
    except (ConfigError, ValueError, OSError) as err:
        if args.debug:
            traceback.print_exc()
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted before the run started", file=sys.stderr)
        return 130

    try:
        jobs = compile_jobs(cfg)
        if workers_arg == "auto":
            workers = 0 if precompiled(cfg) else min(len(jobs), _cores())
            workers = workers if workers >= 2 else 0
        else:
            workers = min(int(workers_arg), len(jobs))
        if workers > 0:
            print(f"compiling the graphs of {len(jobs)} controller runs in {workers} processes "
                  "(once per config, package and torch; --compile-workers 0 skips this)",
                  file=sys.stderr)
            t0 = time.perf_counter()
            for report in precompile(cfg, workers):
                if report.error is not None:
                    print(f"precompile: {report.job} failed ({report.error[:200]}); the run "
                          "compiles it itself", file=sys.stderr)
            print(f"compiled in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    except KeyboardInterrupt:
        print(f"interrupted before the run started (run folder {run_dir})", file=sys.stderr)
        return 130
    except (ValueError, OSError) as err:
        if args.debug:
            traceback.print_exc()
        print(f"error: {err}", file=sys.stderr)
        return 2

    bar = None
    progress = None
    if not args.no_progress:
        from tqdm import tqdm

        exp = cfg.experiment
        total = len(exp.controllers) * len(exp.seeds) * (exp.num_points - 1)
        bar = tqdm(total=total, unit="step", desc=cfg.name, file=sys.stderr)
        progress = bar.update
    try:
        procs = batch_processes(cfg, _cores()) if procs_arg == "auto" else int(procs_arg)
        result = run_experiment(cfg, run_dir, progress=progress, resume=args.resume is not None,
                                batch_processes=procs)
    except RunInterrupted as err:
        if bar is not None:
            bar.close()
        print(f"interrupted: partial results in {err.run_dir}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        # A second Ctrl-C while the partial results were being written, or one after
        # results.csv was complete (while the report or figure was drawn).
        if bar is not None:
            bar.close()
        print(f"interrupted: results so far in {run_dir}", file=sys.stderr)
        return 130
    except (ConfigError, ValueError, OSError) as err:
        if bar is not None:
            bar.close()
        if args.debug:
            traceback.print_exc()
        note = ""
        if args.resume is None and not (run_dir / "results.csv").exists():
            # Made by this call and holding no result (the config, an empty event file).
            shutil.rmtree(run_dir, ignore_errors=True)
            note = " (no results: the run folder was removed)"
        print(f"error: {err}{note}", file=sys.stderr)
        return 2
    except Exception as err:  # noqa: BLE001 - e.g. out of memory: one line, results kept
        if bar is not None:
            bar.close()
        if args.debug:
            traceback.print_exc()
        from i2ris_torch.results import error_line

        print(f"error: {error_line(err)} (finished results in {run_dir}; "
              "--debug shows the traceback)", file=sys.stderr)
        return 1
    if bar is not None:
        bar.close()
    for error in result.worker_errors:
        print(f"batch worker: {error[:300]} (the run did that work itself)", file=sys.stderr)
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    print(result.table)
    print(f"run folder: {Path(result.run_dir)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
