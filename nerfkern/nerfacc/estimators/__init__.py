"""nerfacc's ``estimators``."""

from nerfkern.nerfacc.estimators.base import AbstractEstimator
from nerfkern.nerfacc.estimators.occ_grid import OccGridEstimator
from nerfkern.nerfacc.estimators.prop_net import PropNetEstimator

__all__ = ["AbstractEstimator", "OccGridEstimator", "PropNetEstimator"]
