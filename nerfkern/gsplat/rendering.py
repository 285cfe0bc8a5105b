"""gsplat 1.5.3's ``rasterization``: 3D Gaussians to images, on nerfkern's splatting ops.

The function is gsplat's composition, argument for argument: project the Gaussians
(:func:`~nerfkern.splat_projection.fully_fused_projection`), turn spherical harmonics into
colours (:func:`~nerfkern.splat_projection.spherical_harmonics`, ``+ 0.5``, clamped at 0),
append the depth as a channel for the depth modes, bin the projections into tiles
(:func:`~nerfkern.splat_projection.isect_tiles`, :func:`~nerfkern.splat_projection.isect_offset_encode`)
and blend them front to back (:func:`~nerfkern.splat_raster.rasterize_to_pixels`). Every
step is a nerfkern op with a hand-written backward, so gradients reach ``means``, ``quats``,
``scales`` (or ``covars``), ``opacities``, ``colors``, ``viewmats`` and ``backgrounds``.

:func:`rasterize_with` runs the same composition over any namespace of the six ops; with
the pure-torch twins of :mod:`nerfkern.reference` it is the oracle the tests compare against.
"""

from __future__ import annotations

import math
from enum import Enum
from types import SimpleNamespace
from typing import Dict, Optional, Tuple

import torch
from torch import Tensor

from nerfkern._checks import check_choice, check_int, check_tensor, shape_str

__all__ = ["RollingShutterType", "rasterization", "rasterize_with", "native_ops", "reference_ops"]

RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")
RASTERIZE_MODES = ("classic", "antialiased")
OP_NAMES = ("quat_scale_to_covar_preci", "fully_fused_projection", "spherical_harmonics", "isect_tiles",
            "isect_offset_encode", "rasterize_to_pixels")


class RollingShutterType(Enum):
    """gsplat's shutter types; only ``GLOBAL`` is supported here."""

    ROLLING_TOP_TO_BOTTOM = 0
    ROLLING_LEFT_TO_RIGHT = 1
    ROLLING_BOTTOM_TO_TOP = 2
    ROLLING_RIGHT_TO_LEFT = 3
    GLOBAL = 4


def native_ops() -> SimpleNamespace:
    """The Warp-backed ops the front runs on."""
    from nerfkern import splat_projection, splat_raster

    return SimpleNamespace(**{n: getattr(splat_projection if hasattr(splat_projection, n) else splat_raster, n)
                              for n in OP_NAMES})


def reference_ops() -> SimpleNamespace:
    """The same ops' pure-torch twins (:mod:`nerfkern.reference`)."""
    from nerfkern.reference import splat_projection, splat_raster

    return SimpleNamespace(**{n: getattr(splat_projection if hasattr(splat_projection, n) else splat_raster, n)
                              for n in OP_NAMES})


def _unsupported(option: str, why: str = "") -> NotImplementedError:
    return NotImplementedError(f"nerfkern.gsplat.rasterization: {option} is not supported by nerfkern's gsplat "
                               f"front{': ' + why if why else ''}")


def _check_options(*, distributed, camera_model, with_ut, with_eval3d, radial_coeffs, tangential_coeffs,
                   thin_prism_coeffs, ftheta_coeffs, rolling_shutter, viewmats_rs, sparse_grad,
                   render_mode, rasterize_mode, channel_chunk, tile_size, sh_degree) -> None:
    """Options gsplat has that nerfkern does not build raise ``NotImplementedError`` naming
    the option; bad values of supported ones raise ``ValueError``/``TypeError``."""
    if distributed:
        raise _unsupported("distributed=True", "multi-GPU rendering")
    if camera_model != "pinhole":
        raise _unsupported(f"camera_model={camera_model!r}", "only 'pinhole' cameras")
    if with_ut:
        raise _unsupported("with_ut=True", "the unscented-transform projection")
    if with_eval3d:
        raise _unsupported("with_eval3d=True", "3D evaluation of the Gaussians")
    for name, value in (("radial_coeffs", radial_coeffs), ("tangential_coeffs", tangential_coeffs),
                        ("thin_prism_coeffs", thin_prism_coeffs), ("ftheta_coeffs", ftheta_coeffs),
                        ("viewmats_rs", viewmats_rs)):
        if value is not None:
            raise _unsupported(name, "lens distortion and rolling shutter need the unscented transform")
    if rolling_shutter != RollingShutterType.GLOBAL:
        raise _unsupported(f"rolling_shutter={rolling_shutter}", "rolling shutter")
    if sparse_grad:
        raise _unsupported("sparse_grad=True", "gradients are dense")
    check_choice("render_mode", render_mode, RENDER_MODES)
    check_choice("rasterize_mode", rasterize_mode, RASTERIZE_MODES)
    check_int("channel_chunk", channel_chunk, ge=1)
    check_int("tile_size", tile_size, ge=1)
    if sh_degree is not None:
        check_int("sh_degree", sh_degree, ge=0, le=4)


def _check_shapes(means, quats, scales, covars, opacities, colors, viewmats, Ks, backgrounds, sh_degree):
    for name, t in (("means", means), ("opacities", opacities), ("colors", colors), ("viewmats", viewmats),
                    ("Ks", Ks)):
        check_tensor(name, t)
    if means.dim() < 2 or means.shape[-1] != 3:
        raise ValueError(f"means must have shape [..., N, 3], got {shape_str(means)}")
    batch, n = tuple(means.shape[:-2]), means.shape[-2]
    if viewmats.dim() != len(batch) + 3 or tuple(viewmats.shape[:-3]) != batch or viewmats.shape[-2:] != (4, 4):
        raise ValueError(f"viewmats must have shape {list(batch) + ['C', 4, 4]}, got {shape_str(viewmats)}")
    c = viewmats.shape[-3]
    if tuple(Ks.shape) != batch + (c, 3, 3):
        raise ValueError(f"Ks must have shape {list(batch + (c, 3, 3))}, got {shape_str(Ks)}")
    if covars is None:
        for name, t, last in (("quats", quats, 4), ("scales", scales, 3)):
            check_tensor(name, t)
            if tuple(t.shape) != batch + (n, last):
                raise ValueError(f"{name} must have shape {list(batch + (n, last))}, got {shape_str(t)}")
    elif tuple(check_tensor("covars", covars).shape) != batch + (n, 3, 3):
        raise ValueError(f"covars must have shape {list(batch + (n, 3, 3))}, got {shape_str(covars)}")
    if tuple(opacities.shape) != batch + (n,):
        raise ValueError(f"opacities must have shape {list(batch + (n,))}, got {shape_str(opacities)}")
    nb = len(batch)
    if sh_degree is None:
        ok = (colors.dim() == nb + 2 and tuple(colors.shape[:-1]) == batch + (n,)) or \
             (colors.dim() == nb + 3 and tuple(colors.shape[:-1]) == batch + (c, n))
        want = f"{list(batch) + [n, 'D']} or {list(batch) + [c, n, 'D']}"
    else:
        ok = ((colors.dim() == nb + 3 and tuple(colors.shape[:-2]) == batch + (n,)) or
              (colors.dim() == nb + 4 and tuple(colors.shape[:-2]) == batch + (c, n))) and colors.shape[-1] == 3 \
            and colors.shape[-2] >= (sh_degree + 1) ** 2
        want = (f"{list(batch) + [n, 'K', 3]} or {list(batch) + [c, n, 'K', 3]} with K >= "
                f"{(sh_degree + 1) ** 2} (sh_degree={sh_degree})")
    if not ok:
        raise ValueError(f"colors must have shape {want}, got {shape_str(colors)}")
    if backgrounds is not None:
        check_tensor("backgrounds", backgrounds)
        if backgrounds.dim() != nb + 2 or tuple(backgrounds.shape[:-1]) != batch + (c,):
            raise ValueError(f"backgrounds must have shape {list(batch) + [c, 'D']}, got {shape_str(backgrounds)}")
    return batch, n, c


def rasterize_with(ops, means: Tensor, quats: Optional[Tensor], scales: Optional[Tensor], opacities: Tensor,
                   colors: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int, *,
                   near_plane: float = 0.01, far_plane: float = 1e10, radius_clip: float = 0.0, eps2d: float = 0.3,
                   sh_degree: Optional[int] = None, packed: bool = True, tile_size: int = 16,
                   backgrounds: Optional[Tensor] = None, render_mode: str = "RGB", absgrad: bool = False,
                   rasterize_mode: str = "classic", channel_chunk: int = 32, segmented: bool = False,
                   covars: Optional[Tensor] = None) -> Tuple[Tensor, Tensor, Dict]:
    """:func:`rasterization`'s composition over ``ops`` (a namespace of the six ops:
    :func:`native_ops` or :func:`reference_ops`); the options are checked by the caller."""
    batch, n, c = _check_shapes(means, quats, scales, covars, opacities, colors, viewmats, Ks, backgrounds,
                                sh_degree)
    nb, b = len(batch), math.prod(batch)
    n_images = b * c
    meta: Dict = {}
    if covars is not None:
        rows, cols = (0, 0, 0, 1, 1, 2), (0, 1, 2, 1, 2, 2)
        covars = covars[..., rows, cols]  # the upper triangle, as gsplat passes it
        quats = scales = None
    proj = ops.fully_fused_projection(means, covars, quats, scales, viewmats, Ks, width, height, eps2d=eps2d,
                                      near_plane=near_plane, far_plane=far_plane, radius_clip=radius_clip,
                                      packed=packed, calc_compensations=rasterize_mode == "antialiased",
                                      opacities=opacities)
    if packed:
        batch_ids, camera_ids, gaussian_ids, radii, means2d, depths, conics, compensations = proj
        rows = batch_ids * n + gaussian_ids  # flat rows of [B, N] (row gathers, cheaper than paired indices)
        rows_c = (batch_ids * c + camera_ids) * n + gaussian_ids  # and of [B, C, N]
        opacities = opacities.reshape(b * n).index_select(0, rows)
        image_ids = batch_ids * c + camera_ids
    else:
        radii, means2d, depths, conics, compensations = proj
        opacities = torch.broadcast_to(opacities[..., None, :], batch + (c, n))
        batch_ids = camera_ids = gaussian_ids = image_ids = None
    if compensations is not None:
        opacities = opacities * compensations
    meta.update(batch_ids=batch_ids, camera_ids=camera_ids, gaussian_ids=gaussian_ids, radii=radii,
                means2d=means2d, depths=depths, conics=conics, opacities=opacities)

    if sh_degree is None:
        if packed:
            colors = (colors.reshape(b * n, -1).index_select(0, rows) if colors.dim() == nb + 2
                      else colors.reshape(b * c * n, -1).index_select(0, rows_c))
        elif colors.dim() == nb + 2:
            colors = torch.broadcast_to(colors[..., None, :, :], batch + (c, n, colors.shape[-1]))
    else:
        campos = torch.inverse(viewmats)[..., :3, 3]  # [..., C, 3]
        k = colors.shape[-2]
        if packed:
            dirs = means.reshape(b * n, 3).index_select(0, rows) - campos.reshape(b * c, 3).index_select(0, image_ids)
            shs = (colors.reshape(b * n, k, 3).index_select(0, rows) if colors.dim() == nb + 3
                   else colors.reshape(b * c * n, k, 3).index_select(0, rows_c))
        else:
            dirs = means[..., None, :, :] - campos[..., None, :]
            shs = (torch.broadcast_to(colors[..., None, :, :, :], batch + (c, n, k, 3)) if colors.dim() == nb + 3
                   else colors)
        masks = (radii > 0).all(dim=-1)
        colors = torch.clamp_min(ops.spherical_harmonics(sh_degree, dirs, shs, masks=masks) + 0.5, 0.0)

    if render_mode in ("RGB+D", "RGB+ED"):
        colors = torch.cat((colors, depths[..., None]), dim=-1)
        if backgrounds is not None:
            backgrounds = torch.cat([backgrounds, backgrounds.new_zeros(batch + (c, 1))], dim=-1)
    elif render_mode in ("D", "ED"):
        colors = depths[..., None]
        if backgrounds is not None:
            backgrounds = backgrounds.new_zeros(batch + (c, 1))

    tile_width = math.ceil(width / float(tile_size))
    tile_height = math.ceil(height / float(tile_size))
    tiles_per_gauss, isect_ids, flatten_ids = ops.isect_tiles(
        means2d, radii, depths, tile_size, tile_width, tile_height, segmented=segmented, packed=packed,
        n_images=n_images,
        image_ids=image_ids, gaussian_ids=gaussian_ids)
    isect_offsets = ops.isect_offset_encode(isect_ids, n_images, tile_width, tile_height)
    isect_offsets = isect_offsets.reshape(batch + (c, tile_height, tile_width))
    meta.update(tile_width=tile_width, tile_height=tile_height, tiles_per_gauss=tiles_per_gauss,
                isect_ids=isect_ids, flatten_ids=flatten_ids, isect_offsets=isect_offsets, width=width,
                height=height, tile_size=tile_size, n_batches=b, n_cameras=c)

    def raster(cols, bgs):
        return ops.rasterize_to_pixels(means2d, conics, cols, opacities, width, height, tile_size, isect_offsets,
                                       flatten_ids, backgrounds=bgs, packed=packed, absgrad=absgrad)

    if colors.shape[-1] > channel_chunk:
        chunks = []
        render_alphas = None
        for i in range(0, colors.shape[-1], channel_chunk):
            part, alphas = raster(colors[..., i:i + channel_chunk],
                                  None if backgrounds is None else backgrounds[..., i:i + channel_chunk])
            chunks.append(part)
            render_alphas = alphas if render_alphas is None else render_alphas
        render_colors = torch.cat(chunks, dim=-1)
    else:
        render_colors, render_alphas = raster(colors, backgrounds)
    if render_mode in ("ED", "RGB+ED"):
        render_colors = torch.cat([render_colors[..., :-1],
                                   render_colors[..., -1:] / render_alphas.clamp(min=1e-10)], dim=-1)
    return render_colors, render_alphas, meta


def render_trusted(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, sh0: Tensor, shN: Tensor,
                   viewmat: Tensor, K: Tensor, width: int, height: int, *, sh_degree: int, tile_size: int = 16,
                   render_mode: str = "RGB") -> Tuple[Tensor, Tensor, Dict]:
    """:func:`rasterization` of ``N`` Gaussians with spherical-harmonics colours ``cat([sh0,
    shN], 1)`` into one camera (``viewmat [4, 4]``, ``K [3, 3]``), dense, classic, no
    backgrounds, ``render_mode`` ``"RGB"`` or ``"RGB+ED"``, the other options at their
    defaults; forward only, for inputs known good (no value checks: the caller is nerfkern's
    own model). The same images and ``meta`` bit for bit, in less time: the checks are skipped,
    the colours come from one kernel reading ``sh0`` and ``shN`` in place, and the rasterizer
    keeps no state for a backward. Call it with gradients disabled."""
    from nerfkern import splat_projection as sp
    from nerfkern import splat_raster as sr

    if render_mode not in ("RGB", "RGB+ED"):
        raise ValueError(f"render_trusted renders 'RGB' or 'RGB+ED', got {render_mode!r}")
    viewmats, Ks = viewmat[None], K[None]
    radii, means2d, depths, conics = sp.project_trusted(means, quats, scales, opacities, viewmats, Ks, width, height,
                                                        0.3, 0.01, 1e10, 0.0)
    campos = torch.inverse(viewmats)[..., :3, 3]
    colors = sp.sh_colors_trusted(sh_degree, means, campos, sh0, shN, radii[0],
                                  depths[0] if render_mode == "RGB+ED" else None)
    tile_width = math.ceil(width / float(tile_size))
    tile_height = math.ceil(height / float(tile_size))
    tiles_per_gauss, isect_ids, flatten_ids = sp.isect_tiles(means2d, radii, depths, tile_size, tile_width,
                                                             tile_height, n_images=1)
    _, tile_bits = sp.key_bits(1, tile_width * tile_height)
    isect_offsets, _ = sp.offsets_and_order(isect_ids, 1, tile_width, tile_height, tile_bits)  # sorted ids
    opacities = opacities[None]
    render_colors, render_alphas = sr.rasterize_trusted(means2d[0], conics[0], colors, opacities[0], width, height,
                                                        tile_size, isect_offsets, flatten_ids)
    render_colors, render_alphas = render_colors[None], render_alphas[None]
    if render_mode == "RGB+ED":
        render_colors = torch.cat([render_colors[..., :-1],
                                   render_colors[..., -1:] / render_alphas.clamp(min=1e-10)], dim=-1)
    meta = dict(batch_ids=None, camera_ids=None, gaussian_ids=None, radii=radii, means2d=means2d, depths=depths,
                conics=conics, opacities=opacities, tile_width=tile_width, tile_height=tile_height,
                tiles_per_gauss=tiles_per_gauss, isect_ids=isect_ids, flatten_ids=flatten_ids,
                isect_offsets=isect_offsets, width=width, height=height, tile_size=tile_size, n_batches=1, n_cameras=1)
    return render_colors, render_alphas, meta


def rasterization(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, colors: Tensor, viewmats: Tensor, Ks: Tensor,
    width: int, height: int, near_plane: float = 0.01, far_plane: float = 1e10, radius_clip: float = 0.0,
    eps2d: float = 0.3, sh_degree: Optional[int] = None, packed: bool = True, tile_size: int = 16,
    backgrounds: Optional[Tensor] = None, render_mode: str = "RGB", sparse_grad: bool = False,
    absgrad: bool = False, rasterize_mode: str = "classic", channel_chunk: int = 32, distributed: bool = False,
    camera_model: str = "pinhole", segmented: bool = False, covars: Optional[Tensor] = None,
    with_ut: bool = False, with_eval3d: bool = False, radial_coeffs: Optional[Tensor] = None,
    tangential_coeffs: Optional[Tensor] = None, thin_prism_coeffs: Optional[Tensor] = None,
    ftheta_coeffs=None, rolling_shutter: RollingShutterType = RollingShutterType.GLOBAL,
    viewmats_rs: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Dict]:
    """Rasterize 3D Gaussians (``N`` of them) into ``C`` pinhole cameras (gsplat 1.5.3's
    ``rasterization``, same arguments, defaults and return values).

    Args:
        means: ``[..., N, 3]``; quats ``[..., N, 4]`` (wxyz, any non-zero length); scales
            ``[..., N, 3]``; opacities ``[..., N]``; or ``covars`` ``[..., N, 3, 3]`` in place
            of quats and scales.
        colors: ``[..., (C,) N, D]`` (any channel count) or, with ``sh_degree``, spherical
            harmonics coefficients ``[..., (C,) N, K, 3]``, ``K >= (sh_degree + 1)^2``.
        viewmats: world-to-camera ``[..., C, 4, 4]``; Ks: ``[..., C, 3, 3]``.
        width, height: image size in pixels.
        near_plane, far_plane, radius_clip, eps2d: the projection's culling and dilation.
        packed: project into the packed layout (only the visible (camera, Gaussian) pairs).
        tile_size: the tile edge in pixels.
        backgrounds: ``[..., C, D]`` or None.
        render_mode: ``"RGB"``, ``"D"`` (accumulated depth), ``"ED"`` (expected depth:
            accumulated depth / alpha), ``"RGB+D"``, ``"RGB+ED"``.
        absgrad: also accumulate ``meta["means2d"].absgrad`` in backward.
        rasterize_mode: ``"classic"`` or ``"antialiased"`` (opacities times the projection's
            compensation factor).
        channel_chunk: rasterize at most this many channels per pass.

    Options gsplat has and nerfkern does not build (``distributed``, camera models other than
    ``"pinhole"``, ``with_ut``, ``with_eval3d``, lens distortion coefficients, rolling
    shutter, ``sparse_grad``) raise ``NotImplementedError`` naming the option.

    Returns:
        ``(render_colors, render_alphas, meta)``: ``[..., C, height, width, D']`` (``D'`` the
        channel count of the mode), ``[..., C, height, width, 1]``, and gsplat's ``meta`` dict
        (``radii``, ``means2d``, ``depths``, ``conics``, ``opacities``, ``tiles_per_gauss``,
        ``isect_ids``, ``flatten_ids``, ``isect_offsets``, the ids of the packed layout,
        ``width``, ``height``, ``tile_size``, ``tile_width``, ``tile_height``, ``n_batches``,
        ``n_cameras``).

    Example:
        >>> means = torch.tensor([[0.0, 0.0, 2.0]]); quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
        >>> scales = torch.full((1, 3), 0.1); opacities = torch.tensor([0.9]); colors = torch.ones(1, 3)
        >>> K = torch.tensor([[[50.0, 0.0, 16.0], [0.0, 50.0, 16.0], [0.0, 0.0, 1.0]]])
        >>> rgb, alpha, meta = rasterization(means, quats, scales, opacities, colors, torch.eye(4)[None], K, 32, 32)
        >>> rgb.shape, alpha.shape, round(alpha[0, 16, 16, 0].item(), 3)
        (torch.Size([1, 32, 32, 3]), torch.Size([1, 32, 32, 1]), 0.866)
    """
    _check_options(distributed=distributed, camera_model=camera_model, with_ut=with_ut, with_eval3d=with_eval3d,
                   radial_coeffs=radial_coeffs, tangential_coeffs=tangential_coeffs,
                   thin_prism_coeffs=thin_prism_coeffs, ftheta_coeffs=ftheta_coeffs,
                   rolling_shutter=rolling_shutter, viewmats_rs=viewmats_rs, sparse_grad=sparse_grad,
                   render_mode=render_mode, rasterize_mode=rasterize_mode,
                   channel_chunk=channel_chunk, tile_size=tile_size, sh_degree=sh_degree)
    return rasterize_with(native_ops(), means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                          near_plane=near_plane, far_plane=far_plane, radius_clip=radius_clip, eps2d=eps2d,
                          sh_degree=sh_degree, packed=packed, tile_size=tile_size, backgrounds=backgrounds,
                          render_mode=render_mode, absgrad=absgrad, rasterize_mode=rasterize_mode,
                          channel_chunk=channel_chunk, segmented=segmented, covars=covars)
