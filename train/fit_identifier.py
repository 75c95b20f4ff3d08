"""Fit the RBF identifier (docs/method.md §3) on the shipped bench data and write its asset.

    python train/fit_identifier.py [--config configs/x.yaml] [--set rbf.num_basis=20]
                                   [--data CSV] [--out i2ris_torch/assets/identifier]

Consecutive bench rows give the transitions ``x[k] -> x[k+1]`` under ``u[k] = theta[k+1] -
theta[k]``; k-means centres, widths ``d_max/sqrt(2N)`` and ridge-pretrained weights are written
to ``<out>.pt`` (tensors) and ``<out>.json`` (the same numbers plus a fit summary).

The shipped assets are ``identifier`` (the defaults, N = 10) and ``identifier_n15``
(``python train/fit_identifier.py --config configs/tuned.yaml --out
i2ris_torch/assets/identifier_n15``); a run uses whichever records its ``rbf`` fit settings and
the bench data's SHA-256 (``i2ris_torch.factory.build_model``) and fits anything else.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
from pathlib import Path

import torch

from i2ris_torch.config import ConfigError, config_to_dict, load_config
from i2ris_torch.data import DEFAULT_BENCH_CSV, load_bench_data
from i2ris_torch.models.rbf import RBFModel
from i2ris_torch.results import check_output_file
from i2ris_torch.types import DOF_NAMES

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "i2ris_torch" / "assets" / "identifier"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=None, help="YAML run config (rbf section used)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="dotted override, e.g. rbf.num_basis=20")
    parser.add_argument("--data", default=str(DEFAULT_BENCH_CSV), help="bench CSV")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="asset path without suffix")
    args = parser.parse_args(argv)
    try:
        # Before the fit, so that it never ends in a failed write.
        if args.out.endswith(("/", os.sep)) or Path(args.out).is_dir():
            raise ValueError(f"--out {args.out}: is a folder; give an asset path without "
                             f"suffix (e.g. {Path(args.out) / 'identifier'})")
        check_output_file(Path(args.out).with_suffix(".pt"))
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)  # an OSError now, not later
        cfg = load_config(args.config, args.set)
        x, u, x_next = load_bench_data(args.data).transitions()
        # Fit and store the asset at full precision.
        model = RBFModel(x.shape[1], cfg.rbf.num_basis).to(torch.float64)
        model.fit_centers(x, u, seed=cfg.rbf.kmeans_seed, n_init=cfg.rbf.kmeans_n_init)
        summary = model.pretrain(x, u, x_next, ridge=cfg.rbf.ridge)
        meta = {
            "rbf": config_to_dict(cfg.rbf),
            "data": Path(args.data).name,
            "data_sha256": hashlib.sha256(Path(args.data).read_bytes()).hexdigest(),
            "num_transitions": int(x.shape[0]),
            "fit": summary,
        }
        paths = model.save(args.out, meta)
    except (ConfigError, ValueError, OSError) as err:
        print(f"fit_identifier: {err}", file=sys.stderr)
        return 2
    print(f"RBF identifier, N = {model.num_basis} per DoF, {x.shape[0]} bench transitions")
    print("| DoF | one-step RMSE frozen [deg] | residual var | noise var (lag-1) "
          "| model-error var | width |")
    print("|---|---|---|---|---|---|")
    for d, name in enumerate(DOF_NAMES[: model.num_dofs]):
        print(f"| {name} | {summary['rmse'][d]:.4f} | {summary['residual_var'][d]:.4f} | "
              f"{summary['noise_var'][d]:.4f} | {summary['model_error_var'][d]:.4f} | "
              f"{float(model.widths[d, 0]):.4f} |")
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
