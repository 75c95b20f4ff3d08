"""Latency of the RBF identifier's Kalman weight update (docs/method.md §4) and of its forward pass.

    python eval/bench_kalman.py [--repeats 200] [--threads 1] [--compile]
                                [--out eval/results/bench_kalman.json]

Times ``RBFIdentifier.update`` (one batched predict + measurement step of every episode and
DoF) for B = 1 and B = 1024, and the forward ``x + f_hat(x, u) u`` for MPPI-shaped inputs
(B, M, D), eager (and with ``--compile`` also ``torch.compile(update, fullgraph=True)``), on
one CPU thread by default (``torch.set_num_threads``). Prints a Markdown table and writes JSON
with the medians [us] and the settings.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from i2ris_torch.config import KalmanConfig
from i2ris_torch.models.rbf import RBFIdentifier

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "bench_kalman.json"


def _median_us(fn, repeats: int, warmup: int = 20) -> float:  # noqa: ANN001
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


def _bench(batch: int, repeats: int, dtype: torch.dtype, preset: str, compiled: bool) -> float:
    ident = RBFIdentifier.pretrained(kalman=KalmanConfig(preset=preset), dtype=dtype)
    ident.reset(batch)
    g = torch.Generator().manual_seed(0)
    x = 10 * torch.randn(batch, 2, generator=g, dtype=dtype)
    u = 0.05 * torch.randn(batch, 2, generator=g, dtype=dtype)
    x_next = ident(x, u) + 0.3 * torch.randn(batch, 2, generator=g, dtype=dtype)
    update = torch.compile(ident.update, fullgraph=True, dynamic=False) if compiled else (
        ident.update)
    return _median_us(lambda: update(x, u, x_next), repeats)


def _bench_forward(batch: int, samples: int, repeats: int, dtype: torch.dtype) -> float:
    ident = RBFIdentifier.pretrained(dtype=dtype)
    ident.reset(batch)
    g = torch.Generator().manual_seed(0)
    x = 10 * torch.randn(batch, samples, 2, generator=g, dtype=dtype)
    u = 0.05 * torch.randn(batch, samples, 2, generator=g, dtype=dtype)
    with torch.no_grad():
        return _median_us(lambda: ident(x, u), repeats)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200, help="timed calls per case")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--compile", action="store_true",
                        help="also time torch.compile(update) (compiles once per case)")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="JSON file to write")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.threads < 1:
        print("bench_kalman: --repeats and --threads must be >= 1", file=sys.stderr)
        return 2
    from i2ris_torch.results import check_output_file, check_thread_count

    try:  # before the measurement, so that it never ends in a failed write
        check_thread_count(args.threads)
        check_output_file(args.out)
    except ValueError as err:
        print(f"bench_kalman: {err}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    rows = []
    for dtype in (torch.float32, torch.float64):
        name = str(dtype).removeprefix("torch.")
        for batch in (1, 1024):
            for compiled in (False, True) if args.compile else (False,):
                us = _bench(batch, args.repeats, dtype, "default", compiled)
                rows.append({"op": "update (compiled)" if compiled else "update", "B": batch,
                             "M": None, "dtype": name, "median_us": us})
        for batch, samples in ((1, 20), (1, 1024), (16, 1024)):
            us = _bench_forward(batch, samples, args.repeats, dtype)
            rows.append({"op": "forward", "B": batch, "M": samples, "dtype": name,
                         "median_us": us})
    print(f"RBF identifier latency, torch.set_num_threads({args.threads}), "
          f"torch {torch.__version__}, {platform.processor() or platform.machine()}, "
          f"median of {args.repeats} calls (D = 2, N = 10, default preset)")
    print()
    print("| op | B | M | dtype | median [us] |")
    print("|---|---|---|---|---|")
    for r in rows:
        m = "-" if r["M"] is None else r["M"]
        print(f"| {r['op']} | {r['B']} | {m} | {r['dtype']} | {r['median_us']:.1f} |")
    out = Path(args.out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({
            "benchmark": "bench_kalman",
            "threads": args.threads,
            "repeats": args.repeats,
            "torch": torch.__version__,
            "machine": platform.machine(),
            "processor": platform.processor(),
            "rows": rows,
        }, indent=2) + "\n")
    except OSError as err:
        print(f"bench_kalman: cannot write {out}: {err}", file=sys.stderr)
        return 2
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
