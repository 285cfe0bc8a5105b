"""Reference twins of the estimators: the same classes on the reference ops (no Warp)."""

from nerfkern.reference.estimators.occ_grid import OccGridEstimator
from nerfkern.reference.estimators.prop_net import PropNetEstimator

__all__ = ["OccGridEstimator", "PropNetEstimator"]
