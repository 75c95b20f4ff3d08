"""One job of :func:`i2ris_torch.experiment.precompile`, in a process of its own.

    python -m i2ris_torch.precompile_worker CONFIG.pkl CONTROLLER BATCH THREADS STEPS RESULT.json

Runs ``STEPS`` control steps of controller ``CONTROLLER`` at ``BATCH`` episodes per call on
``THREADS`` torch threads (the pickled ``RunConfig`` in ``CONFIG.pkl``), which traces and keeps
that controller's graphs, and writes ``{"seconds": wall, "error": null | "Type: message"}`` to
``RESULT.json``. Exit code 0 when the job finished, 1 when it raised (the error is in the
result file), 2 on bad arguments.
"""

from __future__ import annotations

import json
import math
import pickle
import sys
import time
from pathlib import Path


def main(argv: list[str]) -> int:
    """Run the job that ``argv`` names (module docstring); the exit code."""
    if len(argv) != 6:
        print("usage: python -m i2ris_torch.precompile_worker CONFIG.pkl CONTROLLER BATCH "
              "THREADS STEPS RESULT.json", file=sys.stderr)
        return 2
    config, controller, batch, threads, steps, result = argv
    start = time.perf_counter()
    try:
        from i2ris_torch.experiment import CompileJob, _compile_job

        cfg = pickle.loads(Path(config).read_bytes())
        seconds = _compile_job(cfg, CompileJob(controller, int(batch), int(threads)),
                               int(steps))
        out: dict[str, object] = {"seconds": seconds, "error": None}
    except Exception as err:  # noqa: BLE001 - reported to the parent, which goes on
        seconds = time.perf_counter() - start
        out = {"seconds": seconds if math.isfinite(seconds) else None,
               "error": f"{type(err).__name__}: {err}"}
    Path(result).write_text(json.dumps(out))
    return 0 if out["error"] is None else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
