"""nerfacc 0.5.3's public API on nerfkern: ``import nerfkern.nerfacc as nerfacc`` runs nerfacc
code on the CPU and on CUDA, with nothing to compile; after :func:`install`, code that imports
``nerfacc`` (``from nerfacc.estimators.occ_grid import OccGridEstimator``) runs unchanged.

The modules mirror nerfacc's (``volrend``, ``scan``, ``pack``, ``pdf``, ``grid``,
``data_specs``, ``cameras``, ``estimators.occ_grid``, ``estimators.prop_net``) with nerfacc's
signatures, defaults, return types and semantics, built on nerfkern's ops. Where nerfkern's
native API differs on purpose (tensor ``searchsorted``; sorted ``ray_indices``), these
modules behave as nerfacc does; where nerfacc is wrong (its ``exclusive_prod`` backward
divides by the input), they are right. The differences are listed in the README.
"""

import importlib
import pkgutil
import sys

from nerfkern._hook import register_modules
from nerfkern.nerfacc.data_specs import RayIntervals, RaySamples
from nerfkern.nerfacc.estimators.occ_grid import OccGridEstimator
from nerfkern.nerfacc.estimators.prop_net import PropNetEstimator
from nerfkern.nerfacc.grid import ray_aabb_intersect, traverse_grids
from nerfkern.nerfacc.pack import pack_info
from nerfkern.nerfacc.pdf import importance_sampling, searchsorted
from nerfkern.nerfacc.scan import exclusive_prod, exclusive_sum, inclusive_prod, inclusive_sum
from nerfkern.nerfacc.version import __version__
from nerfkern.nerfacc.volrend import (accumulate_along_rays, render_transmittance_from_alpha,
                                      render_transmittance_from_density, render_visibility_from_alpha,
                                      render_visibility_from_density, render_weight_from_alpha,
                                      render_weight_from_density, rendering)

#: nerfacc 0.5.3's ``__all__``, unchanged (:func:`install` is nerfkern's own).
__all__ = [
    "__version__",
    "inclusive_prod",
    "exclusive_prod",
    "inclusive_sum",
    "exclusive_sum",
    "pack_info",
    "render_visibility_from_alpha",
    "render_visibility_from_density",
    "render_weight_from_alpha",
    "render_weight_from_density",
    "render_transmittance_from_alpha",
    "render_transmittance_from_density",
    "accumulate_along_rays",
    "rendering",
    "importance_sampling",
    "searchsorted",
    "RayIntervals",
    "RaySamples",
    "ray_aabb_intersect",
    "traverse_grids",
    "OccGridEstimator",
    "PropNetEstimator",
]


def install() -> None:
    """Register this package as ``nerfacc`` in ``sys.modules``, with every submodule under its
    nerfacc name (``nerfacc.volrend``, ``nerfacc.estimators.occ_grid``, ...), so that code
    written for nerfacc 0.5.3 runs unchanged on nerfkern. Call it before that code imports
    nerfacc; calling it again does nothing.

    Raises ``RuntimeError`` when another ``nerfacc`` (the real package) is already imported:
    its modules and objects would otherwise mix with these.
    """
    prefix = __name__
    modules = {"nerfacc": sys.modules[prefix]}
    for info in pkgutil.walk_packages(__path__, prefix + "."):
        modules["nerfacc" + info.name[len(prefix):]] = importlib.import_module(info.name)
    register_modules("nerfacc", prefix, modules)
