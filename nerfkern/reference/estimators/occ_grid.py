"""Reference twin of :class:`nerfkern.OccGridEstimator`: the same estimator on the reference
ops (:func:`nerfkern.reference.traverse_grids` and the reference visibility tests)."""

from nerfkern.estimators.occ_grid import OccGridEstimator as _OccGridEstimator

__all__ = ["OccGridEstimator"]


class OccGridEstimator(_OccGridEstimator):
    """Twin of :class:`nerfkern.OccGridEstimator`: the same class, marching with the pure-torch
    :func:`nerfkern.reference.traverse_grids` (no Warp)."""

    def _ops(self):
        from nerfkern.reference import grid, rendering

        return (grid.march_intervals, rendering.render_visibility_from_density, rendering.render_visibility_from_alpha,
                grid.compact_samples)
