"""Fit the ``gmr_hysteresis`` plant (docs/method.md §10) on bench data; write its assets.

    python train/fit_hysteresis_plant.py [--config configs/x.yaml] [--set gmr.num_components=15]
                                         [--data CSV] [--out DIR]

With no ``--data`` it refits both shipped assets: ``bench_data_realistic.csv`` into
``i2ris_torch/assets/hysteresis/realistic/`` and ``bench_data.csv`` into ``.../default/``
(``plant.pt`` + ``plant.json`` with the sha256 of the state and of the bench CSV).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from i2ris_torch.config import ConfigError, load_config
from i2ris_torch.data import CSV_COLUMNS, DEFAULT_BENCH_CSV, REALISTIC_BENCH_CSV, load_bench_data
from i2ris_torch.models.hysteresis import fit_hysteresis_assets


def check_sweeps(csv: str) -> None:
    """Raise a ValueError naming ``csv`` when a motor never moves in it.

    The fit learns each DoF's loop from the motor's sweeps and drops the samples where it
    stands still: with a constant motor nothing is left, and the fit failed with numpy's
    RuntimeWarning and "inputs must have shape (n, d) with n >= 2, got (0, 1)".
    """
    data = load_bench_data(csv)
    for j in range(data.theta.shape[1]):
        if np.ptp(data.theta[:, j]) == 0.0:
            raise ValueError(f"{csv}: {CSV_COLUMNS[1 + j]} is constant over all {len(data)} "
                             "rows: the data has no sweep segments to fit the hysteresis on")


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=None, help="YAML run config (gmr section used)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="dotted override, e.g. gmr.seed=1")
    parser.add_argument("--data", default=None, help="bench CSV (default: both shipped ones)")
    parser.add_argument("--out", default=None,
                        help="asset folder (default: the shipped folder of the CSV)")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    jobs = [(args.data, args.out)] if args.data is not None else [
        (str(REALISTIC_BENCH_CSV), args.out and f"{args.out}/realistic"),
        (str(DEFAULT_BENCH_CSV), args.out and f"{args.out}/default"),
    ]
    try:
        cfg = load_config(args.config, args.set)
        for csv, out in jobs:
            check_sweeps(csv)
            try:
                meta = fit_hysteresis_assets(csv, cfg.gmr, out)
            except ValueError as err:
                # The fit's own messages name the arrays, not the file they came from.
                if str(err).startswith(csv):
                    raise
                raise ValueError(f"{csv}: {err}") from None
            print(f"{meta['bench_data_file']}:")
            print(json.dumps({"fit": meta["fit"], "characteristics": meta["characteristics"]},
                             indent=2))
    except (ConfigError, ValueError, OSError) as err:
        print(f"fit_hysteresis_plant: {err}", file=sys.stderr)
        return 2
    print(f"done in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
