"""``python -m sitl.warm``: compile (or load) every flight kernel once, before vehicles start.

Consumes: nothing; imports every module that defines a flight kernel (:mod:`sitl.fused`
imports them all).
Publishes: the compiled kernels in numba's on-disk cache (the ``__pycache__`` beside the
sources), and on stderr "compiling the flight kernels (first run) ..." with the time taken
when that cache was cold (:func:`tiltswarm.jit.warm`). A launcher runs it once before it
starts N vehicle processes, so that they load the compiled code instead of racing to compile
it (they would compile once anyway, one at a time: ``warm`` holds a lock).
"""

from __future__ import annotations

import sitl.fused  # noqa: F401 - registers every flight kernel
from tiltswarm.jit import warm


def main() -> int:
    warm()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
