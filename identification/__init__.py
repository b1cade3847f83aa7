"""NI-constrained continuous-time identification (paper Section 4) and NI / PR checks."""

from identification.identify import IdentifiedModel, identify

__all__ = ["IdentifiedModel", "identify"]
