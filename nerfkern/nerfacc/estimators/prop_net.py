"""nerfacc's ``estimators.prop_net``: :class:`PropNetEstimator`, ``get_proposal_requires_grad_fn``
and the fused ``_pdf_loss`` (nerfkern's :func:`~nerfkern.pdf_loss` kernel)."""

import torch
from torch import Tensor

from nerfkern import _checks as C
from nerfkern.data_specs import RayIntervals
from nerfkern.estimators.prop_net import PropNetEstimator, _transform_stot, get_proposal_requires_grad_fn
from nerfkern.pdf import pdf_loss

__all__ = ["PropNetEstimator", "get_proposal_requires_grad_fn"]
_ = _transform_stot


def _pdf_loss(segments_query: RayIntervals, cdfs_query: Tensor, segments_key: RayIntervals, cdfs_key: Tensor,
              eps: float = 1e-7) -> Tensor:
    """nerfacc's ``_pdf_loss``: ``max(w - w_outer, 0)^2 / (w + eps)`` per query interval, with
    ``w`` the query CDF's increments and ``w_outer`` the key CDF's mass over the key intervals
    that the query interval overlaps. Batched query: ``[..., S]`` for edges ``[..., S + 1]``;
    packed query (with ``is_left``/``is_right``): one value per interval, in order. The key is
    batched or packed (``packed_info``)."""
    if not isinstance(segments_query, RayIntervals) or not isinstance(segments_key, RayIntervals):
        raise TypeError("segments_query and segments_key must be RayIntervals")
    key_info = segments_key.packed_info
    if key_info is None and segments_key.ray_indices is not None:
        from nerfkern.pack import pack_info

        key_info = pack_info(segments_key.ray_indices)
    key_vals = segments_key.vals
    if segments_query.vals.dim() > 1:
        q = segments_query.vals
        w = cdfs_query[..., 1:] - cdfs_query[..., :-1]
        return pdf_loss(q[..., :-1], q[..., 1:], w, key_vals, cdfs_key, None, key_info, eps)
    if segments_query.is_left is None or segments_query.is_right is None:
        raise ValueError("a packed segments_query needs is_left and is_right")
    info = segments_query.packed_info
    vals = segments_query.vals
    if info is None:
        if segments_query.ray_indices is None:
            raise ValueError("a packed segments_query needs packed_info or ray_indices")
        ray_of_edge = segments_query.ray_indices
        n_rays = key_info.shape[0] if key_info is not None else key_vals.numel() // key_vals.shape[-1]
    else:
        C.check_tensor("segments_query.packed_info", info, dtype=torch.int64, dim=2)
        n_rays = info.shape[0]
        ends = info[:, 0] + info[:, 1]
        ray_of_edge = torch.searchsorted(ends, torch.arange(vals.shape[0], device=vals.device), right=True)
    right = segments_query.is_right
    counts = torch.zeros(n_rays, dtype=torch.int64, device=vals.device).index_add_(
        0, ray_of_edge[right].clamp_max(max(n_rays - 1, 0)), torch.ones_like(ray_of_edge[right]))
    q_info = torch.stack([torch.cumsum(counts, 0) - counts, counts], -1)
    w = cdfs_query[right] - cdfs_query[segments_query.is_left]
    return pdf_loss(vals[segments_query.is_left], vals[right], w, key_vals, cdfs_key, q_info, key_info, eps)
