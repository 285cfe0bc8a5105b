"""nerfkern: numerically verified NeRF volume-rendering kernels.

The ops are NVIDIA Warp kernels (the same source runs on the CPU and on CUDA) wrapped as
``torch.library`` custom ops with hand-written backward kernels, so they work with
autograd and ``torch.compile``. Every op has a pure-torch twin of the same name and
signature in :mod:`nerfkern.reference`, which imports neither Warp nor the kernels.

Attributes load on first use, so ``import nerfkern.reference`` stays free of Warp.
"""

import importlib

__version__ = "0.1.0"

#: Public ops; each has a same-named, same-signature twin in :mod:`nerfkern.reference`.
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

_HOME = {
    "volume_render": "rendering",
    "volume_render_quadrature": "rendering",
    "render_transmittance_from_density": "rendering",
    "render_transmittance_from_alpha": "rendering",
    "render_weight_from_density": "rendering",
    "render_weight_from_alpha": "rendering",
    "render_visibility_from_density": "rendering",
    "render_visibility_from_alpha": "rendering",
    "accumulate_along_rays": "rendering",
    "inclusive_sum": "scan",
    "exclusive_sum": "scan",
    "inclusive_prod": "scan",
    "exclusive_prod": "scan",
    "pack_info": "scan",
    "searchsorted": "sampling",
    "sample_pdf": "sampling",
    "sample_pdf_inverse_cdf": "sampling",
    "merge_sorted": "sampling",
    "distortion_loss": "losses",
    "positional_encoding": "encoding",
    "RenderOutput": "_outputs",
    "set_value_checks": "_validate",
    "value_checks_enabled": "_validate",
}


def __getattr__(name: str):
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module 'nerfkern' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"nerfkern.{home}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_HOME))
