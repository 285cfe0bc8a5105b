"""Transmittance estimators (nerfacc 0.5.3's ``estimators``): where along each ray to sample.

:class:`~nerfkern.estimators.occ_grid.OccGridEstimator` skips empty space with a
multi-level occupancy grid, marched by :func:`nerfkern.traverse_grids`.
"""

from nerfkern.estimators.base import AbstractEstimator
from nerfkern.estimators.occ_grid import OccGridEstimator

__all__ = ["AbstractEstimator", "OccGridEstimator"]
