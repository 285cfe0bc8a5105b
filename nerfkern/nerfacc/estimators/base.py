"""nerfacc's ``estimators.base``."""

from nerfkern.estimators.base import AbstractEstimator

__all__ = ["AbstractEstimator"]
