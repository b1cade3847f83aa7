"""tiltswarm: flight-stack software for swarms of multi-tilt tricopters.

This package holds what the other top-level packages share and imports none of them: the
parameter declaration machinery (:mod:`tiltswarm.params`), rotation math in the paper's
conventions (:mod:`tiltswarm.rotation`), links, logs and sessions. The console entry point is
:mod:`ground_station.cli`, on top of every package.
"""

__version__ = "0.1.0"
