"""nerfacc's ``scan``: inclusive/exclusive sums and products along rays, batched ``[..., n]``
(along the last dim) or packed with ``packed_info``, on nerfkern's scan kernels.

``exclusive_prod``'s gradient is exact also where an input is 0 (nerfacc's divides by the
input, which is NaN/inf there, e.g. at ``alpha == 1`` in ``1 - alpha``).
"""

from typing import Optional

from torch import Tensor

from nerfkern import scan as _scan

__all__ = ["inclusive_sum", "exclusive_sum", "inclusive_prod", "exclusive_prod"]


def inclusive_sum(inputs: Tensor, packed_info: Optional[Tensor] = None) -> Tensor:
    """Inclusive sum along each ray (nerfacc's ``inclusive_sum``)."""
    return _scan.inclusive_sum(inputs, packed_info)


def exclusive_sum(inputs: Tensor, packed_info: Optional[Tensor] = None) -> Tensor:
    """Exclusive sum along each ray (nerfacc's ``exclusive_sum``)."""
    return _scan.exclusive_sum(inputs, packed_info)


def inclusive_prod(inputs: Tensor, packed_info: Optional[Tensor] = None) -> Tensor:
    """Inclusive product along each ray (nerfacc's ``inclusive_prod``)."""
    return _scan.inclusive_prod(inputs, packed_info)


def exclusive_prod(inputs: Tensor, packed_info: Optional[Tensor] = None) -> Tensor:
    """Exclusive product along each ray (nerfacc's ``exclusive_prod``), exact gradient at zeros."""
    return _scan.exclusive_prod(inputs, packed_info)
