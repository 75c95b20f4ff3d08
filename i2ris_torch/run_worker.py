"""Batched runs of :func:`i2ris_torch.experiment.run_experiment` in a process of its own.

    python -m i2ris_torch.run_worker CONFIG.pkl THREADS

Serves the jobs its parent writes to stdin, one line each, ``CONTROLLER_INDEX SEED RESULT.pt``
(an empty line or end of input ends it): runs that controller's batched closed loop of every
reference × repeat on that evaluation seed, exactly as the parent would
(:meth:`i2ris_torch.experiment.BatchRunner.run`), on ``THREADS`` torch threads, and saves the
:class:`~i2ris_torch.sim.SimResult` tensors to ``RESULT.pt``. On stdout it answers
``i2ris:step`` after every control step and ``i2ris:ok`` or ``i2ris:error Type: message`` after
every job; other output goes to stderr. Exit code 0 at the end of input, 2 on bad arguments,
130 on Ctrl-C.
"""

from __future__ import annotations

import os
import pickle
import sys
from pathlib import Path
from typing import TextIO

PREFIX = "i2ris:"


def _say(out: TextIO, line: str) -> None:
    out.write(f"{PREFIX}{line}\n")
    out.flush()


def main(argv: list[str]) -> int:
    """Serve jobs from stdin (module docstring); the exit code."""
    if len(argv) != 2 or not argv[1].isdigit() or int(argv[1]) < 1:
        print("usage: python -m i2ris_torch.run_worker CONFIG.pkl THREADS", file=sys.stderr)
        return 2
    # The protocol owns stdout: anything else written to it, by Python or by a C library or
    # child process (a compiler) that inherits file descriptor 1, goes to stderr instead.
    sys.stdout.flush()
    proto = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    try:
        import torch

        from i2ris_torch.experiment import BatchRunner

        torch.set_num_threads(int(argv[1]))
        cfg = pickle.loads(Path(argv[0]).read_bytes())
        runner = BatchRunner(cfg)
        for line in sys.stdin:
            fields = line.split(maxsplit=2)
            if not fields:
                break
            try:
                index, seed, result = int(fields[0]), int(fields[1]), fields[2].strip()
                sim = runner.run(index, seed, lambda _k: _say(proto, "step"))
                torch.save(runner.pack(sim), result)
                _say(proto, "ok")
            except Exception as err:  # noqa: BLE001 - reported to the parent, which reruns it
                message = f"{type(err).__name__}: {err}".replace("\n", " ")
                _say(proto, f"error {message[:500]}")
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
