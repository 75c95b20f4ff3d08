"""Run an evaluation config: ``python eval/run.py CONFIG [--set key=value ...] [--out DIR]``.

Writes a new run folder (config.yaml, TensorBoard events, results.csv, results.md, fig4.png).
Exit codes: 0 success, 2 bad input (one line on stderr; ``--debug`` shows the traceback),
130 interrupted (finished results kept).
"""

from __future__ import annotations

import argparse
import signal
import sys
import traceback
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", help="YAML run config, e.g. configs/paper.yaml")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="dotted override, e.g. mppi.num_samples=64")
    parser.add_argument("--out", default=None, help="run folder (must be new or empty)")
    parser.add_argument("--root", default="runs", help="where new run folders go (default runs/)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    args = parser.parse_args(argv)

    # A run started from a shell or job that ignores SIGINT inherits that; install our own
    # handler so Ctrl-C always stops cleanly with the finished results written.
    signal.signal(signal.SIGINT, signal.default_int_handler)

    from i2ris_torch.config import ConfigError, load_config
    from i2ris_torch.experiment import RunInterrupted, make_run_dir, run_experiment

    try:
        cfg = load_config(args.config, args.overrides)
        run_dir = make_run_dir(args.root, cfg.name, args.out)
    except (ConfigError, ValueError) as err:
        if args.debug:
            traceback.print_exc()
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted before the run started", file=sys.stderr)
        return 130

    bar = None
    progress = None
    if not args.no_progress:
        from tqdm import tqdm

        exp = cfg.experiment
        total = len(exp.controllers) * (exp.num_points - 1)
        bar = tqdm(total=total, unit="step", desc=cfg.name, file=sys.stderr)
        progress = bar.update
    try:
        result = run_experiment(cfg, run_dir, progress=progress)
    except RunInterrupted as err:
        if bar is not None:
            bar.close()
        print(f"interrupted: partial results in {err.run_dir}", file=sys.stderr)
        return 130
    except (ConfigError, ValueError) as err:
        if bar is not None:
            bar.close()
        if args.debug:
            traceback.print_exc()
        print(f"error: {err}", file=sys.stderr)
        return 2
    if bar is not None:
        bar.close()
    print(result.table)
    print(f"run folder: {Path(result.run_dir)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
