"""The public ops of nerfkern and the modules they live in: the one list of names.

Every op has a same-named, same-signature pure-torch twin in the module of the same name
under :mod:`nerfkern.reference` (``nerfkern.rendering.volume_render`` and
``nerfkern.reference.rendering.volume_render``). ``nerfkern.__all__``,
``nerfkern.reference.__all__`` and the API test are built from this table.
"""

#: public op -> its module (under ``nerfkern`` and under ``nerfkern.reference``)
OPS = {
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
    "pack_info": "pack",
    "searchsorted": "sampling",
    "sample_pdf": "sampling",
    "sample_pdf_inverse_cdf": "sampling",
    "merge_sorted": "sampling",
    "distortion_loss": "losses",
    "positional_encoding": "encoding",
    "hash_grid_encoding": "hashgrid",
    "spherical_harmonics_encoding": "harmonics",
    "contract": "contraction",
    "quat_scale_to_covar_preci": "splat_projection",
    "fully_fused_projection": "splat_projection",
    "spherical_harmonics": "splat_projection",
    "isect_tiles": "splat_projection",
    "isect_offset_encode": "splat_projection",
    "rasterize_to_pixels": "splat_raster",
    "ray_aabb_intersect": "grid",
    "traverse_grids": "grid",
    "OccGridEstimator": "estimators.occ_grid",
    "importance_sampling": "pdf",
    "searchsorted_segments": "pdf",
    "pdf_loss": "pdf",
    "interlevel_loss": "pdf",
    "PropNetEstimator": "estimators.prop_net",
}

#: other public names of ``nerfkern`` -> their modules (no twins)
EXTRAS = {
    "RenderOutput": "_outputs",
    "set_value_checks": "_checks",
    "value_checks_enabled": "_checks",
    "HashGridEncoding": "hashgrid",
    "SceneContraction": "contraction",
    "RayIntervals": "data_specs",
    "RaySamples": "data_specs",
}
