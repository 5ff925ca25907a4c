"""``python -m mbc_gcs.flight.jopt_worker``: J_opt in a process of its own, for a flight.

Reads a pickled ``(grid, n)`` from standard input (written by the flight that started it: its
own process, never the network), computes :func:`mbc_gcs.metrics.j_opt` (with the same cache)
and prints the value. See :func:`mbc_gcs.flight.loop.j_opt_beside` for why a process.
"""

from __future__ import annotations

import pickle
import sys


def main() -> int:
    from mbc_gcs.metrics import j_opt

    grid, n = pickle.loads(sys.stdin.buffer.read())  # noqa: S301 - our own parent's data
    print(repr(float(j_opt(grid, int(n)).value)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
