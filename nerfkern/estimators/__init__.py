"""Transmittance estimators (nerfacc 0.5.3's ``estimators``): where along each ray to sample.

:class:`~nerfkern.estimators.occ_grid.OccGridEstimator` skips empty space with a
multi-level occupancy grid, marched by :func:`nerfkern.traverse_grids`;
:class:`~nerfkern.estimators.prop_net.PropNetEstimator` samples from proposal networks' CDFs.
"""

from nerfkern.estimators.base import AbstractEstimator
from nerfkern.estimators.occ_grid import OccGridEstimator
from nerfkern.estimators.prop_net import PropNetEstimator

__all__ = ["AbstractEstimator", "OccGridEstimator", "PropNetEstimator"]
