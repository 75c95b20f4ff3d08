"""Tune one controller of a config with Optuna: ``python eval/tune.py CONFIG --space SPACE``.

Each trial sets the sampled values (one per dotted key of the search-space file) on CONFIG
and runs one controller (``--controller``, default the first) on the tuning references and
tuning seeds (docs/method.md §9), never the evaluation seeds. Objective: the worst, over
references and DoFs, mean ratio RMSE / noise floor (``--multi-objective``: that and the ms
per control step of a short B = 1 timing run, a Pareto front). TPE with ``--seed``; median
pruning after each reference.

The study lives in ``--storage`` (default the SQLite file ``<out>/study.db``); running the
same command again resumes it. ``--trials N`` counts trials in total over every worker and
run. ``--workers K`` runs K processes here; workers on other machines join with the same
``--storage URL --study NAME`` (e.g. ``postgresql://user:pass@host/db``).

Writes study.csv, best.yaml (a full config for eval/run.py), summary.yaml, PNG plots and
TensorBoard hparams (``<out>/tensorboard``) into the study folder; ``--evaluate`` then runs
best.yaml on the evaluation seeds into ``<out>/evaluation``.
Exit codes: 0 success, 2 bad input (one line on stderr; ``--debug`` shows the traceback),
1 every finished trial failed (the first error on stderr, each trial's in ``study.csv``)
or the study failed otherwise (one line; finished trials kept),
130 interrupted (finished trials kept).
"""

from __future__ import annotations

import argparse
import signal
import sys
import traceback
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", help="base YAML run config, e.g. configs/tuned.yaml")
    parser.add_argument("--space", required=True, metavar="SPACE.yaml",
                        help="search space: one entry per dotted config key")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="dotted override of the base config")
    parser.add_argument("--trials", type=int, default=None,
                        help="trials in total over all workers and runs (default 20, or no "
                             "limit with --timeout)")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="start no trial after S seconds (a running trial finishes)")
    parser.add_argument("--study", default=None, metavar="NAME",
                        help="study name (default <config name>-<controller>)")
    parser.add_argument("--storage", default=None, metavar="URL",
                        help="RDB storage URL shared by all workers (default "
                             "sqlite:///<out>/study.db)")
    parser.add_argument("--workers", type=int, default=1, metavar="K",
                        help="worker processes on this machine (default 1)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="study folder (default <root>/study-<study name>); the same folder "
                             "resumes the study")
    parser.add_argument("--root", default="runs", help="where study folders go (default runs/)")
    parser.add_argument("--controller", default=None, metavar="NAME",
                        help="the controller to tune (default the config's first)")
    parser.add_argument("--seed", type=int, default=0, help="sampler seed (default 0)")
    parser.add_argument("--multi-objective", action="store_true",
                        help="minimise (worst ratio, ms per step): a Pareto front, no pruning")
    parser.add_argument("--heartbeat", type=int, default=30, metavar="S",
                        help="trial heartbeat [s]; a trial silent for 3x that (a killed "
                             "worker) is marked FAIL (default 30)")
    parser.add_argument("--prune-startup", type=int, default=5, metavar="N",
                        help="finished trials before the median pruner prunes (default 5)")
    parser.add_argument("--evaluate", action="store_true",
                        help="then run best.yaml on the evaluation seeds into <out>/evaluation")
    parser.add_argument("--no-plots", action="store_true", help="no PNG plots")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--verbose", action="store_true", help="show Optuna's trial log")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    return parser


def _fail(err: BaseException, debug: bool) -> int:
    if debug:
        traceback.print_exc()
    print(f"error: {err}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # Ctrl-C always stops cleanly (a shell or job may have left SIGINT ignored).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        import optuna

        from i2ris_torch.config import ConfigError
        from i2ris_torch.experiment import RunInterrupted
        from i2ris_torch.tuning import (
            StudyInterrupted,
            evaluate_best,
            prepare_study,
            run_study,
        )
    except KeyboardInterrupt:
        print("interrupted before the study started", file=sys.stderr)
        return 130
    except ImportError as err:
        print(f"error: {err} (install the tuning extra: pip install -e '.[tune]')",
              file=sys.stderr)
        return 2
    optuna.logging.set_verbosity(optuna.logging.INFO if args.verbose else optuna.logging.ERROR)

    n_trials = args.trials if args.trials is not None else (None if args.timeout else 20)
    try:
        setup = prepare_study(
            args.config, args.space, overrides=args.overrides, controller=args.controller,
            study_name=args.study, storage=args.storage, out=args.out, root=args.root,
            n_trials=n_trials, timeout=args.timeout, workers=args.workers, seed=args.seed,
            multi_objective=args.multi_objective, heartbeat=args.heartbeat,
            prune_startup=args.prune_startup,
        )
    except (ConfigError, ValueError, OSError) as err:
        return _fail(err, args.debug)
    except KeyboardInterrupt:
        print("interrupted before the study started", file=sys.stderr)
        return 130

    bar = None
    progress = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=n_trials, unit="trial", desc=setup.study_name, file=sys.stderr)

        def progress(p, bar=bar):  # type: ignore[no-untyped-def]
            bar.n = p.finished
            if p.best is not None:
                bar.set_postfix(best=f"{p.best:.4g}", refresh=False)
            bar.refresh()

    try:
        summary = run_study(setup, progress=progress, plots=not args.no_plots)
    except StudyInterrupted as err:
        if bar is not None:
            bar.close()
        s = err.summary
        print(f"interrupted: {s.counts.get('complete', 0)} completed trials kept in "
              f"{s.study_dir}; run the same command to resume", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        print(f"interrupted: finished trials kept in {setup.study_dir}", file=sys.stderr)
        return 130
    except (ConfigError, ValueError, OSError) as err:
        if bar is not None:
            bar.close()
        return _fail(err, args.debug)
    except Exception as err:  # noqa: BLE001 - unforeseen (e.g. the storage): one line
        if bar is not None:
            bar.close()
        if args.debug:
            traceback.print_exc()
        from i2ris_torch.results import error_line

        print(f"error: {error_line(err)} (finished trials kept in "
              f"{setup.study_dir}; --debug shows the traceback)", file=sys.stderr)
        return 1
    if bar is not None:
        bar.close()

    c = summary.counts
    print(f"study {summary.study_name}: {c['total']} trials ({c['complete']} complete, "
          f"{c['pruned']} pruned, {c['fail']} failed, {c['running']} running) in "
          f"{summary.wall_s:.1f} s" + (f", {summary.mean_trial_s:.1f} s per completed trial"
                                       if summary.mean_trial_s is not None else ""))
    if summary.best_number is None:
        print("no completed trial: no best.yaml")
        if summary.first_error is not None and not c["complete"] and not c["pruned"]:
            print(f"error: every finished trial failed; the first with {summary.first_error} "
                  f"(study.csv's error column has each trial's)", file=sys.stderr)
            return 1
    else:
        values = ", ".join(f"{n} {v:.4g}" for n, v in zip(setup.objective_names,
                                                           summary.best_values, strict=True))
        mean = (f", mean ratio {summary.best_mean_ratio:.4g}"
                if summary.best_mean_ratio is not None else "")
        print(f"best trial {summary.best_number}: {values}{mean}; {summary.best_params}")
        print(f"best config: {summary.best_config}")
    print(f"study folder: {Path(summary.study_dir)}")
    if not args.evaluate:
        return 0

    bar = None
    eval_progress = None
    if not args.no_progress:
        from tqdm import tqdm

        from i2ris_torch.config import load_config

        bar = tqdm(unit="step", desc="evaluation", file=sys.stderr)
        if summary.best_config is not None:
            exp = load_config(summary.best_config).experiment
            bar.total = len(exp.controllers) * (exp.num_points - 1)
        eval_progress = bar.update
    try:
        result = evaluate_best(summary.study_dir, progress=eval_progress)
    except RunInterrupted as err:
        if bar is not None:
            bar.close()
        # A later --evaluate starts a new evaluation folder; this one is finished by run.py.
        print(f"interrupted: partial evaluation in {err.run_dir}; finish it with "
              f"python eval/run.py --resume {err.run_dir}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        print("interrupted during the evaluation", file=sys.stderr)
        return 130
    except (ConfigError, ValueError, OSError) as err:
        if bar is not None:
            bar.close()
        return _fail(err, args.debug)
    if bar is not None:
        bar.close()
    print(result.table)
    print(f"evaluation run folder: {result.run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
