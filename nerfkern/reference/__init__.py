"""Pure-torch twins of every public nerfkern op: same names, same signatures, same semantics.

Dtype-generic (float64 works), differentiable by torch autograd, and free of Warp: use them
to verify the kernels, or as a readable specification of what each op computes.
"""

from nerfkern._outputs import RenderOutput
from nerfkern.reference._segments import pack_info
from nerfkern.reference.encoding import positional_encoding
from nerfkern.reference.rendering import (
    accumulate_along_rays,
    render_transmittance_from_alpha,
    render_transmittance_from_density,
    render_visibility_from_alpha,
    render_visibility_from_density,
    render_weight_from_alpha,
    render_weight_from_density,
    volume_render,
    volume_render_quadrature,
)
from nerfkern.reference.losses import distortion_loss
from nerfkern.reference.sampling import merge_sorted, sample_pdf, sample_pdf_inverse_cdf, searchsorted
from nerfkern.reference.scan import exclusive_prod, exclusive_sum, inclusive_prod, inclusive_sum

__all__ = [
    "volume_render",
    "volume_render_quadrature",
    "render_transmittance_from_density",
    "render_transmittance_from_alpha",
    "render_weight_from_density",
    "render_weight_from_alpha",
    "render_visibility_from_density",
    "render_visibility_from_alpha",
    "accumulate_along_rays",
    "inclusive_sum",
    "exclusive_sum",
    "inclusive_prod",
    "exclusive_prod",
    "pack_info",
    "searchsorted",
    "sample_pdf",
    "sample_pdf_inverse_cdf",
    "merge_sorted",
    "distortion_loss",
    "positional_encoding",
]
