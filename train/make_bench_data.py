"""Regenerate the shipped bench data set (docs/method.md §2) from a config.

    python train/make_bench_data.py [--config configs/x.yaml] [--set bench.seed=1] [--out PATH]

With no arguments it rewrites ``i2ris_torch/data/bench_data.csv`` byte for byte.
"""

from __future__ import annotations

import argparse
import sys

from i2ris_torch.config import ConfigError, load_config
from i2ris_torch.data import DEFAULT_BENCH_CSV, generate_bench_data


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=None, help="YAML run config (bench section used)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="dotted override, e.g. bench.seed=1")
    parser.add_argument("--out", default=str(DEFAULT_BENCH_CSV), help="CSV to write")
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config, args.set)
        path = generate_bench_data(cfg.bench).to_csv(args.out)
    except (ConfigError, ValueError, OSError) as err:
        print(f"make_bench_data: {err}", file=sys.stderr)
        return 2
    except MemoryError:  # e.g. bench.rate_hz=1e12: trillions of samples
        print("make_bench_data: the bench data does not fit in memory (bench.rate_hz and the "
              "sweep's duration set the number of samples)", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
