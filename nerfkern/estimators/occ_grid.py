"""nerfacc 0.5.3's ``OccGridEstimator``: empty-space skipping with a multi-level occupancy grid.

The marching (:func:`nerfkern.traverse_grids`) and the visibility tests
(:func:`nerfkern.render_visibility_from_density` / ``_from_alpha``) run on nerfkern's ops; the
grid bookkeeping (cell sampling, the EMA update, camera coverage) is torch code, as in
nerfacc. This module imports no Warp: the ops are looked up when first used, so the
reference twin (:class:`nerfkern.reference.estimators.occ_grid.OccGridEstimator`, the same
class on the reference ops) stays Warp-free.
"""

from __future__ import annotations

import numbers
from typing import Callable, List, Optional, Tuple, Union

import torch
from torch import Tensor

from nerfkern import _checks as C
from nerfkern.estimators.base import AbstractEstimator

__all__ = ["OccGridEstimator"]


def _enlarge_aabb(aabb: Tensor, factor: float) -> Tensor:
    """The box with the same centre and ``factor`` times the extent."""
    center = (aabb[:3] + aabb[3:]) / 2
    extent = (aabb[3:] - aabb[:3]) / 2
    return torch.cat([center - extent * factor, center + extent * factor])


def _meshgrid3d(res: Tensor, device: Union[torch.device, str] = "cpu") -> Tensor:
    """int64 ``[rx, ry, rz, 3]`` voxel coordinates (``ij`` order)."""
    rx, ry, rz = res.tolist()
    axes = [torch.arange(r, dtype=torch.long) for r in (rx, ry, rz)]
    return torch.stack(torch.meshgrid(axes, indexing="ij"), dim=-1).to(device)


def _check_resolution(resolution) -> Tensor:
    if isinstance(resolution, Tensor):
        if resolution.shape != (3,) or resolution.is_floating_point() or resolution.dtype == torch.bool:
            raise ValueError(f"resolution must be an int, 3 ints or an integer tensor of shape [3], "
                             f"got a {resolution.dtype} tensor of shape {C.shape_str(resolution)}")
        values = resolution.tolist()
    elif isinstance(resolution, (list, tuple)):
        if len(resolution) != 3:
            raise ValueError(f"resolution must have 3 entries, got {len(resolution)}")
        values = list(resolution)
    else:
        values = [resolution] * 3
    values = [C.check_int("resolution", v, ge=1) for v in values]
    if values[0] * values[1] * values[2] > C.INT32_MAX:
        raise ValueError(f"resolution {values} has more than 2**31 - 1 cells")
    return torch.tensor(values, dtype=torch.int32)


def _check_roi(roi_aabb) -> Tensor:
    if isinstance(roi_aabb, (list, tuple)):
        if len(roi_aabb) != 6 or not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in roi_aabb):
            raise ValueError(f"roi_aabb must be 6 numbers {{xmin, ymin, zmin, xmax, ymax, zmax}}, got {roi_aabb!r}")
        roi_aabb = torch.tensor(roi_aabb, dtype=torch.float32)
    if not isinstance(roi_aabb, Tensor):
        raise TypeError(f"roi_aabb must be a list of 6 numbers or a tensor, got {type(roi_aabb).__name__}")
    if roi_aabb.dtype not in C.FLOATS:
        raise TypeError(f"roi_aabb must be float32 or float64, got {roi_aabb.dtype}")
    if roi_aabb.shape != (6,):
        raise ValueError(f"roi_aabb must have shape [6], got {C.shape_str(roi_aabb)}")
    if not bool(torch.isfinite(roi_aabb).all()) or not bool((roi_aabb[3:] > roi_aabb[:3]).all()):
        raise ValueError(f"roi_aabb must be finite with min < max on every axis, got {roi_aabb.tolist()}")
    return roi_aabb


class OccGridEstimator(AbstractEstimator):
    """Occupancy-grid estimator for empty-space skipping (Instant-NGP; nerfacc 0.5.3's API).

    Level ``l`` of the grid covers ``roi_aabb`` enlarged ``2**l`` times about its centre with
    ``resolution`` voxels; where levels overlap, the finest decides.

    Args:
        roi_aabb: ``{xmin, ymin, zmin, xmax, ymax, zmax}`` (6 numbers, or a float tensor
            ``[6]``, whose dtype the boxes keep).
        resolution: voxels per axis: an int, 3 ints or an integer tensor ``[3]``.
        levels: number of nested levels ``>= 1``.

    Buffers (saved in ``state_dict``, as in nerfacc): ``resolution`` int32 ``[3]``, ``aabbs``
    ``[levels, 6]``, ``occs`` float32 ``[levels * cells_per_lvl]`` (EMA occupancy; -1 marks
    cells no camera sees) and ``binaries`` bool ``[levels, rx, ry, rz]``. Not saved:
    ``grid_coords`` int64 ``[cells_per_lvl, 3]`` and ``grid_indices`` int64
    ``[cells_per_lvl]``. Attributes ``cells_per_lvl`` and ``levels``.

    Example:
        >>> est = OccGridEstimator([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0], resolution=8, levels=2)
        >>> est.binaries[:] = True
        >>> ray_indices, t_starts, t_ends = est.sampling(torch.tensor([[-3.0, 0.1, 0.1]]),
        ...                                                torch.tensor([[1.0, 0.0, 0.0]]), render_step_size=0.5)
        >>> t_starts.tolist()   # the level-1 box [-2, 2]^3 spans t in [1, 5]
        [1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5]
    """

    DIM: int = 3

    def __init__(self, roi_aabb: Union[List[int], Tensor], resolution: Union[int, List[int], Tensor] = 128,
                 levels: int = 1, **kwargs) -> None:
        super().__init__()
        if "contraction_type" in kwargs:
            raise ValueError("`contraction_type` is not supported anymore for nerfacc >= 0.4.0.")
        if kwargs:
            raise TypeError(f"OccGridEstimator got unexpected keyword arguments: {', '.join(sorted(kwargs))}")
        resolution = _check_resolution(resolution)
        roi_aabb = _check_roi(roi_aabb)
        levels = C.check_int("levels", levels, ge=1)
        aabbs = torch.stack([_enlarge_aabb(roi_aabb, 2**i) for i in range(levels)], dim=0)
        self.cells_per_lvl = int(resolution.prod().item())
        self.levels = levels
        self.register_buffer("resolution", resolution)
        self.register_buffer("aabbs", aabbs)
        self.register_buffer("occs", torch.zeros(self.levels * self.cells_per_lvl))
        self.register_buffer("binaries", torch.zeros([levels] + resolution.tolist(), dtype=torch.bool))
        grid_coords = _meshgrid3d(resolution).reshape(self.cells_per_lvl, self.DIM)
        self.register_buffer("grid_coords", grid_coords, persistent=False)
        self.register_buffer("grid_indices", torch.arange(self.cells_per_lvl), persistent=False)
        self._occs_mean_cache = None  # (occs, its version, occs.mean()): see _occs_mean

    # the ops this estimator runs on (the reference twin overrides this)
    def _ops(self):
        from nerfkern import grid, rendering

        return (grid.march_intervals, rendering.render_visibility_from_density, rendering.render_visibility_from_alpha,
                grid.compact_samples)

    @torch.no_grad()
    def sampling(
        self,
        rays_o: Tensor,
        rays_d: Tensor,
        sigma_fn: Optional[Callable] = None,
        alpha_fn: Optional[Callable] = None,
        near_plane: float = 0.0,
        far_plane: float = 1e10,
        t_min: Optional[Tensor] = None,
        t_max: Optional[Tensor] = None,
        render_step_size: float = 1e-3,
        early_stop_eps: float = 1e-4,
        alpha_thre: float = 0.0,
        stratified: bool = False,
        cone_angle: float = 0.0,
    ) -> Tuple[Tensor, Tensor, Tensor]:
        """Samples along the rays in occupied cells, optionally thinned by the field.

        The rays are marched through ``binaries`` (:func:`nerfkern.traverse_grids`) from
        ``max(near_plane, t_min)`` to ``min(far_plane, t_max)`` with ``render_step_size`` and
        ``cone_angle``; ``stratified`` shifts each ray's start by ``U[0, render_step_size)``
        (``torch.rand``). If ``sigma_fn`` (or else ``alpha_fn``) is given and
        ``early_stop_eps > 0`` or ``alpha_thre > 0``, it is evaluated on all samples
        ``(t_starts, t_ends, ray_indices) -> [n_samples]`` and only the visible samples are
        kept: transmittance ``T_i >= early_stop_eps`` (so a ray stops once it is opaque) and
        ``alpha_i >= min(alpha_thre, occs.mean())``.

        Args:
            rays_o, rays_d: float ``[n_rays, 3]`` origins and normalised directions.
            sigma_fn, alpha_fn: optional callbacks returning densities / opacities ``[n_samples]``.
            near_plane, far_plane: marching range. t_min, t_max: optional per-ray ``[n_rays]``
                bounds of it.
            render_step_size: step (``<= 0``: one sample per occupied voxel).
            early_stop_eps, alpha_thre: visibility thresholds (see above).
            stratified: random start offsets. cone_angle: step growth ``>= 0``.

        Returns:
            ``(ray_indices, t_starts, t_ends)``: int64 ``[n_samples]`` (sorted) and float
            ``[n_samples]`` twice. Not differentiable.
        """
        early_stop_eps = C.check_real("early_stop_eps", early_stop_eps, ge=0.0)
        alpha_thre = C.check_real("alpha_thre", alpha_thre, ge=0.0)
        for name, fn in (("sigma_fn", sigma_fn), ("alpha_fn", alpha_fn)):
            if fn is not None and not callable(fn):
                raise TypeError(f"{name} must be callable or None, got {type(fn).__name__}")
        ray_indices, t_starts, t_ends, packed_info = self.march(
            rays_o, rays_d, near_plane=near_plane, far_plane=far_plane, t_min=t_min, t_max=t_max,
            render_step_size=render_step_size, stratified=stratified, cone_angle=cone_angle)
        if (alpha_thre > 0.0 or early_stop_eps > 0.0) and (sigma_fn is not None or alpha_fn is not None):
            name, fn = ("sigmas", sigma_fn) if sigma_fn is not None else ("alphas", alpha_fn)
            if t_starts.shape[0] != 0:
                values = fn(t_starts, t_ends, ray_indices)
            else:
                values = torch.empty((0,), dtype=t_starts.dtype, device=t_starts.device)
            if not isinstance(values, Tensor) or values.shape != t_starts.shape:
                shape = C.shape_str(values) if isinstance(values, Tensor) else type(values).__name__
                raise ValueError(f"{name} from {name[:-1]}_fn must have shape [n_samples] = "
                                 f"{C.shape_str(t_starts)}, got {shape}")
            ray_indices, t_starts, t_ends = self.keep_visible(
                ray_indices, t_starts, t_ends, packed_info, early_stop_eps=early_stop_eps, alpha_thre=alpha_thre,
                **{name: values})
        return ray_indices, t_starts, t_ends

    @torch.no_grad()
    def march(self, rays_o: Tensor, rays_d: Tensor, near_plane: float = 0.0, far_plane: float = 1e10,
              t_min: Optional[Tensor] = None, t_max: Optional[Tensor] = None, render_step_size: float = 1e-3,
              stratified: bool = False, cone_angle: float = 0.0) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """The first half of :meth:`sampling` (nerfkern extension): every sample the grid gives,
        before any visibility test. Arguments as :meth:`sampling`'s.

        Returns:
            ``(ray_indices, t_starts, t_ends, packed_info)``: int64 ``[n_samples]`` (sorted),
            float ``[n_samples]`` twice and int64 ``[n_rays, 2]``, for :meth:`keep_visible`.
        """
        march = self._ops()[0]
        if not isinstance(rays_o, Tensor):
            raise TypeError(f"rays_o must be a torch.Tensor, got {type(rays_o).__name__}")
        if rays_o.dim() != 2 or rays_o.shape[-1] != 3:
            raise ValueError(f"rays_o must have shape [n_rays, 3], got {C.shape_str(rays_o)}")
        near_plane = C.check_real("near_plane", near_plane)
        far_plane = C.check_real("far_plane", far_plane)
        render_step_size = C.check_real("render_step_size", render_step_size, finite=True)
        C.check_bool("stratified", stratified)
        near_planes = torch.full_like(rays_o[..., 0], fill_value=near_plane)
        far_planes = torch.full_like(rays_o[..., 0], fill_value=far_plane)
        for name, t in (("t_min", t_min), ("t_max", t_max)):
            if t is not None and (not isinstance(t, Tensor) or t.shape != near_planes.shape):
                raise ValueError(f"{name} must be a tensor of shape [n_rays={rays_o.shape[0]}]")
        if t_min is not None:
            near_planes = torch.clamp(near_planes, min=t_min)
        if t_max is not None:
            far_planes = torch.clamp(far_planes, max=t_max)
        if stratified:
            near_planes += torch.rand_like(near_planes) * render_step_size
        # traverse_grids' samples as intervals (vals[is_left], vals[is_right]), written directly
        return march(rays_o, rays_d, self.binaries, self.aabbs.to(rays_o.dtype), near_planes, far_planes,
                     render_step_size, cone_angle)

    @torch.no_grad()
    def keep_visible(self, ray_indices: Tensor, t_starts: Tensor, t_ends: Tensor, packed_info: Tensor, *,
                     sigmas: Optional[Tensor] = None, alphas: Optional[Tensor] = None, early_stop_eps: float = 1e-4,
                     alpha_thre: float = 0.0, return_mask: bool = False):
        """The second half of :meth:`sampling` (nerfkern extension): of :meth:`march`'s samples,
        keep those with transmittance ``T_i >= early_stop_eps`` and ``alpha_i >= min(alpha_thre,
        occs.mean())``, judged from ``sigmas`` (or else ``alphas``) ``[n_samples]``.

        Returns ``(ray_indices, t_starts, t_ends)`` of the kept samples, in :meth:`march`'s
        order; with ``return_mask=True`` also the bool ``[n_samples]`` mask that picked them
        (``t_starts[mask]`` are the kept ``t_starts``), so that per-sample values computed
        for the visibility test can be carried over to the kept samples."""
        _, vis_density, vis_alpha, compact = self._ops()
        early_stop_eps = C.check_real("early_stop_eps", early_stop_eps, ge=0.0)
        alpha_thre = C.check_real("alpha_thre", alpha_thre, ge=0.0)
        if (sigmas is None) == (alphas is None):
            raise ValueError("keep_visible needs exactly one of sigmas and alphas")
        if alpha_thre > 0.0:  # (with 0 the threshold is 0 whatever the mean)
            alpha_thre = max(min(alpha_thre, self._occs_mean()), 0.0)  # < 0 (invisible cells): no test
        if sigmas is not None:
            masks = vis_density(t_starts, t_ends, sigmas.to(t_starts.dtype), packed_info=packed_info,
                                early_stop_eps=early_stop_eps, alpha_thre=alpha_thre)
        else:
            masks = vis_alpha(alphas.to(t_starts.dtype), packed_info=packed_info, early_stop_eps=early_stop_eps,
                              alpha_thre=alpha_thre)
        C.check_bool("return_mask", return_mask)
        kept = compact(masks, packed_info, ray_indices, t_starts, t_ends)
        return (*kept, masks) if return_mask else kept

    def _occs_mean(self) -> float:
        """``occs.mean()`` as a Python float, read from the tensor again only after ``occs`` has
        changed (another tensor, or an in-place write, which bumps its version counter), so
        that steps between grid updates do not wait on a reduction and a host read. (Writes
        that bypass the version counter, through ``occs.data`` or a NumPy view, are not seen.)"""
        occs = self.occs
        try:
            version = occs._version
        except RuntimeError:  # an inference-mode tensor keeps no version counter
            return occs.mean().item()
        cached = self._occs_mean_cache
        if cached is not None and cached[0] is occs and cached[1] == version:
            return cached[2]
        value = occs.mean().item()
        self._occs_mean_cache = (occs, version, value)
        return value

    @torch.no_grad()
    def update_every_n_steps(self, step: int, occ_eval_fn: Callable, occ_thre: float = 1e-2,
                             ema_decay: float = 0.95, warmup_steps: int = 256, n: int = 16) -> None:
        """Update the grid every ``n`` training steps (call it every step, in training mode).

        An update evaluates ``occ_eval_fn(x [N, 3]) -> [N, 1]`` (occupancy, e.g. density times
        the step size) at one uniformly jittered point per chosen cell; during warm-up
        (``step < warmup_steps``) in every visible cell (``occs >= 0``), afterwards in
        ``cells_per_lvl // 4`` uniform random cells (the visible ones) plus as many random
        occupied cells, per level. Then ``occs = max(occs * ema_decay, occ)`` in those cells
        and ``binaries = occs > min(mean of the visible occs, occ_thre)``.

        Raises:
            RuntimeError: when the module is not in training mode (as in nerfacc).
        """
        if not self.training:
            raise RuntimeError("You should only call this function only during training. "
                               "Please call _update() directly if you want to update the field during inference.")
        step = C.check_int("step", step)
        n = C.check_int("n", n, ge=1)
        if not callable(occ_eval_fn):
            raise TypeError(f"occ_eval_fn must be callable, got {type(occ_eval_fn).__name__}")
        if step % n == 0:
            self._update(step=step, occ_eval_fn=occ_eval_fn, occ_thre=occ_thre, ema_decay=ema_decay,
                         warmup_steps=warmup_steps)

    @torch.no_grad()
    def mark_invisible_cells(self, K: Tensor, c2w: Tensor, width: int, height: int, near_plane: float = 0.0,
                             chunk: int = 32**3) -> None:
        """Set ``occs = -1`` in the cells no camera sees (and 0 in the others).

        A cell (its corner ``grid_coords / (resolution - 1)`` mapped into the level's box) is
        visible when it projects inside some camera's image (``0 <= u < width``,
        ``0 <= v < height``, depth ``>= near_plane``) and lies in front of no camera's near
        plane. Call it once before training.

        Args:
            K: intrinsics ``[n_cams, 3, 3]`` or ``[1, 3, 3]``.
            c2w: camera-to-world poses ``[n_cams, 3, 4]`` or ``[n_cams, 4, 4]``.
            width, height: image size in pixels. near_plane: camera near plane.
            chunk: cells per batch (memory).
        """
        for name, t in (("K", K), ("c2w", c2w)):
            if not isinstance(t, Tensor):
                raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if K.dim() != 3 or K.shape[1:] != (3, 3):
            raise ValueError(f"K must have shape [n_cams, 3, 3], got {C.shape_str(K)}")
        if c2w.dim() != 3 or c2w.shape[1:] not in ((3, 4), (4, 4)):
            raise ValueError(f"c2w must have shape [n_cams, 3, 4] or [n_cams, 4, 4], got {C.shape_str(c2w)}")
        if K.shape[0] not in (c2w.shape[0], 1):
            raise ValueError(f"K must have one matrix per camera ({c2w.shape[0]}) or one for all, got {K.shape[0]}")
        width = C.check_int("width", width, ge=1)
        height = C.check_int("height", height, ge=1)
        near_plane = C.check_real("near_plane", near_plane)
        chunk = C.check_int("chunk", chunk, ge=1)

        n_cams = c2w.shape[0]
        w2c_r = c2w[:, :3, :3].transpose(2, 1)
        w2c_t = -w2c_r @ c2w[:, :3, 3:]
        for lvl, indices in enumerate(self._get_all_cells()):
            grid_coords = self.grid_coords[indices]
            for i in range(0, len(indices), chunk):
                x = grid_coords[i:i + chunk] / (self.resolution - 1)
                indices_chunk = indices[i:i + chunk]
                xyzs_w = (self.aabbs[lvl, :3] + x * (self.aabbs[lvl, 3:] - self.aabbs[lvl, :3])).T
                xyzs_c = w2c_r @ xyzs_w + w2c_t
                uvd = K @ xyzs_c
                uv = uvd[:, :2] / uvd[:, 2:]
                in_image = ((uvd[:, 2] >= 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0)
                            & (uv[:, 1] < height))
                covered_by_cam = (uvd[:, 2] >= near_plane) & in_image
                count = covered_by_cam.sum(0) / n_cams
                too_near_to_any_cam = ((uvd[:, 2] < near_plane) & in_image).any(0)
                valid_mask = (count > 0) & (~too_near_to_any_cam)
                cell_ids_base = lvl * self.cells_per_lvl
                self.occs[cell_ids_base + indices_chunk] = torch.where(valid_mask, 0.0, -1.0)

    @torch.no_grad()
    def _all_visible(self) -> bool:
        """Whether every cell is visible (``occs >= 0`` everywhere; a NaN is not)."""
        return bool((self.occs >= 0.0).all())

    @torch.no_grad()
    def _get_all_cells(self, all_visible: Optional[bool] = None) -> List[Tensor]:
        """Per level, the indices of the cells not marked invisible (``occs >= 0``)."""
        if all_visible is None:
            all_visible = self._all_visible()
        if all_visible:
            return [self.grid_indices] * self.levels
        lvl_indices = []
        for lvl in range(self.levels):
            cell_ids = lvl * self.cells_per_lvl + self.grid_indices
            lvl_indices.append(self.grid_indices[self.occs[cell_ids] >= 0.0])
        return lvl_indices

    @torch.no_grad()
    def _sample_uniform_and_occupied_cells(self, n: int, all_visible: Optional[bool] = None) -> List[Tensor]:
        """Per level, ``n`` uniform random visible cells and (up to) ``n`` random occupied cells."""
        if all_visible is None:
            all_visible = self._all_visible()
        lvl_indices = []
        for lvl in range(self.levels):
            uniform_indices = torch.randint(self.cells_per_lvl, (n,), device=self.device)
            if not all_visible:
                cell_ids = lvl * self.cells_per_lvl + uniform_indices
                uniform_indices = uniform_indices[self.occs[cell_ids] >= 0.0]
            occupied_indices = torch.nonzero(self.binaries[lvl].flatten())[:, 0]
            if n < len(occupied_indices):
                selector = torch.randint(len(occupied_indices), (n,), device=self.device)
                occupied_indices = occupied_indices.index_select(0, selector)
            lvl_indices.append(torch.cat([uniform_indices, occupied_indices], dim=0))
        return lvl_indices

    def _last_of_each_cell(self, indices: Tensor) -> Optional[Tensor]:
        """The positions in ``indices`` (cells of one level) that hold the last occurrence of
        their cell, ascending; None when every cell occurs once."""
        n = indices.shape[0]
        pos = torch.arange(n, device=indices.device)
        last = torch.full((self.cells_per_lvl,), -1, dtype=torch.int64, device=indices.device)
        last.scatter_reduce_(0, indices, pos, reduce="amax")
        keep = (last.index_select(0, indices) == pos).nonzero()[:, 0]
        return None if keep.shape[0] == n else keep

    @torch.no_grad()
    def _update(self, step: int, occ_eval_fn: Callable, occ_thre: float = 0.01, ema_decay: float = 0.95,
                warmup_steps: int = 256) -> None:
        """One EMA update of ``occs`` and ``binaries`` (see :meth:`update_every_n_steps`).

        A cell drawn more than once in an update takes the value of its last draw (as the
        assignment ``occs[cells] = ...`` does in nerfacc, on one thread): ``occ_eval_fn`` is
        evaluated only at that draw's point. The jitter is drawn for every draw, so the
        random stream is nerfacc's."""
        all_visible = self._all_visible()
        sampled = step >= warmup_steps
        if sampled:
            lvl_indices = self._sample_uniform_and_occupied_cells(self.cells_per_lvl // 4, all_visible)
        else:
            lvl_indices = self._get_all_cells(all_visible)
        for lvl, indices in enumerate(lvl_indices):
            # every cell (warm-up, all visible): the coordinates as they are
            grid_coords = self.grid_coords if indices is self.grid_indices else self.grid_coords.index_select(0, indices)
            jitter = torch.rand_like(grid_coords, dtype=torch.float32)
            if sampled:  # drawn cells may repeat: the last draw of each decides
                keep = self._last_of_each_cell(indices)
                if keep is not None:
                    indices = indices.index_select(0, keep)
                    grid_coords = grid_coords.index_select(0, keep)
                    jitter = jitter.index_select(0, keep)
            x = (grid_coords + jitter) / self.resolution
            x = self.aabbs[lvl, :3] + x * (self.aabbs[lvl, 3:] - self.aabbs[lvl, :3])
            occ = occ_eval_fn(x).squeeze(-1)
            cell_ids = lvl * self.cells_per_lvl + indices
            self.occs.index_copy_(0, cell_ids, torch.maximum(self.occs.index_select(0, cell_ids) * ema_decay, occ))
        # all visible before the update: still so (the maximum with occ keeps occs >= 0 unless occ is NaN)
        visible = self.occs if self._all_visible() else self.occs[self.occs >= 0]
        thre = torch.clamp(visible.mean(), max=occ_thre)
        self.binaries = (self.occs > thre).view(self.binaries.shape)
