"""gsplat 1.5.3's API on nerfkern's Warp kernels: ``import nerfkern.gsplat as gsplat``.

3D Gaussian splatting code written for gsplat runs on the CPU (and on CUDA) through these
names, with nothing compiled: :func:`rasterization` (pinhole cameras, the classic and the
antialiased modes, the dense and the packed layouts, the depth modes) and the ops it is
built of, each a nerfkern op with a hand-written backward and a pure-torch twin in
:mod:`nerfkern.reference`:

* :func:`quat_scale_to_covar_preci`, :func:`fully_fused_projection`,
  :func:`spherical_harmonics`, :func:`isect_tiles`, :func:`isect_offset_encode`
  (:mod:`nerfkern.splat_projection`);
* :func:`rasterize_to_pixels` (:mod:`nerfkern.splat_raster`).

gsplat's other public names (2DGS, the unscented-transform and 3D-evaluation variants,
``rasterize_to_indices_in_range``, the densification strategies, the compression and the
exporter) are not built: reading one raises ``NotImplementedError`` naming it. Every
deliberate difference from gsplat is listed in the README. :func:`install` registers this
module as ``gsplat`` (``nerfkern run`` does it for a whole program and its children).
"""

from __future__ import annotations

import sys

from nerfkern._hook import register_modules
from nerfkern.gsplat.rendering import RollingShutterType, rasterization
from nerfkern.splat_projection import (fully_fused_projection, isect_offset_encode, isect_tiles,
                                      quat_scale_to_covar_preci, spherical_harmonics)
from nerfkern.splat_raster import rasterize_to_pixels

#: The gsplat release whose API this front follows.
__version__ = "1.5.3"

__all__ = ["rasterization", "quat_scale_to_covar_preci", "fully_fused_projection", "spherical_harmonics",
           "isect_tiles", "isect_offset_encode", "rasterize_to_pixels", "RollingShutterType", "install",
           "__version__"]

#: gsplat 1.5.3's public names that this front does not build.
NOT_BUILT = frozenset({
    "PngCompression", "accumulate", "accumulate_2dgs", "fully_fused_projection_2dgs",
    "fully_fused_projection_with_ut", "proj", "world_to_cam", "rasterize_to_indices_in_range",
    "rasterize_to_indices_in_range_2dgs", "rasterize_to_pixels_2dgs", "rasterize_to_pixels_eval3d",
    "export_splats", "SelectiveAdam", "rasterization_2dgs", "rasterization_inria_wrapper",
    "rasterization_2dgs_inria_wrapper", "DefaultStrategy", "MCMCStrategy", "Strategy",
})


def __getattr__(name: str):
    if name in NOT_BUILT:
        raise NotImplementedError(f"gsplat.{name} is not available in nerfkern's gsplat front (it provides "
                                  f"{', '.join(n for n in __all__ if n not in ('install', '__version__'))})")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def install() -> None:
    """Register this module as ``gsplat`` (and ``gsplat.rendering``) in ``sys.modules``, so
    that code written for gsplat 1.5.3 runs unchanged on nerfkern. Call it before that code
    imports gsplat; calling it again does nothing.

    Raises ``RuntimeError`` when another ``gsplat`` (the real package) is already imported.
    """
    this = sys.modules[__name__]
    modules = {"gsplat": this, "gsplat.rendering": sys.modules["nerfkern.gsplat.rendering"]}
    register_modules("gsplat", __name__, modules)
