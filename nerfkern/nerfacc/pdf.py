"""nerfacc's ``pdf``: ``importance_sampling`` and ``searchsorted`` on ``RayIntervals`` /
``RaySamples``, on nerfkern's kernels (float32 and float64, CPU and CUDA)."""

from typing import Tuple, Union

from torch import Tensor

from nerfkern import pdf as _pdf
from nerfkern.data_specs import RayIntervals, RaySamples

__all__ = ["importance_sampling", "searchsorted"]


def searchsorted(sorted_sequence: Union[RayIntervals, RaySamples],
                 values: Union[RayIntervals, RaySamples]) -> Tuple[Tensor, Tensor]:
    """nerfacc's ``searchsorted``: ``(ids_left, ids_right)`` with
    ``sorted_sequence.vals.gather(-1, ids_left) <= values.vals < sorted_sequence.vals.gather(-1, ids_right)``,
    clamped to each ray's edges (see :func:`nerfkern.searchsorted_segments`)."""
    return _pdf.searchsorted_segments(sorted_sequence, values)


def importance_sampling(intervals: RayIntervals, cdfs: Tensor, n_intervals_per_ray: Union[Tensor, int],
                        stratified: bool = False) -> Tuple[RayIntervals, RaySamples]:
    """nerfacc's ``importance_sampling`` (see :func:`nerfkern.importance_sampling`; the
    stratified jitter comes from torch's global generator)."""
    return _pdf.importance_sampling(intervals, cdfs, n_intervals_per_ray, stratified)
