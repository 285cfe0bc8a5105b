"""The ``u`` draws of ``sample_pdf``, shared by the op and its reference twin (no Warp here).

Sharing them is what lets the twin reproduce the op exactly from the same ``generator``
state: the kernel is what is under test, not torch's random numbers.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor


def draw_u(batch_shape: tuple, n_samples: int, stratified: bool, generator: Optional[torch.Generator],
           dtype: torch.dtype, device: torch.device) -> Tensor:
    """Sorted ``u`` in ``[0, 1]``: ``(k + 0.5) / n`` (shape ``[n]``, shared by every ray) when not
    stratified, ``(k + r_k) / n`` with one ``r_k ~ U[0, 1)`` per ray and stratum (shape
    ``[*batch_shape, n]``, drawn with ``torch.rand(..., generator=generator)``) when stratified."""
    k = torch.arange(n_samples, dtype=dtype, device=device)
    if not stratified:
        return (k + 0.5) / n_samples
    r = torch.rand((*batch_shape, n_samples), generator=generator, dtype=dtype, device=device)
    return (k + r) / n_samples
