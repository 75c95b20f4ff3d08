"""Fit the GMM-GMR plant (docs/method.md §2) on the bench data; write i2ris_torch/assets/.

    python train/fit_plant.py [--config configs/x.yaml] [--set gmr.num_components=15]
                              [--data CSV] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from i2ris_torch.config import ConfigError, load_config
from i2ris_torch.models.plant import ASSET_DIR, fit_plant_assets


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=None, help="YAML run config (gmr section used)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="dotted override, e.g. gmr.seed=1")
    parser.add_argument("--data", default=None, help="bench CSV (default: the shipped one)")
    parser.add_argument("--out", default=str(ASSET_DIR), help="asset folder to write")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    try:
        cfg = load_config(args.config, args.set)
        meta = fit_plant_assets(args.data, cfg.gmr, args.out)
    except (ConfigError, ValueError, OSError) as err:
        print(f"fit_plant: {err}", file=sys.stderr)
        return 2
    print(json.dumps(meta["characteristics"], indent=2))
    print(f"wrote {args.out} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
