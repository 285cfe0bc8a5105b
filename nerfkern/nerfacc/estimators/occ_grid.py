"""nerfacc's ``estimators.occ_grid``: :class:`OccGridEstimator` (nerfkern's)."""

from nerfkern.estimators.occ_grid import OccGridEstimator

__all__ = ["OccGridEstimator"]
