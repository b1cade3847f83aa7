"""tiltswarm: flight-stack software for swarms of multi-tilt tricopters.

This package holds what the other top-level packages share: the console entry point
(:mod:`tiltswarm.cli`), the parameter declaration machinery (:mod:`tiltswarm.params`) and
rotation math in the paper's conventions (:mod:`tiltswarm.rotation`).
"""

__version__ = "0.1.0"
