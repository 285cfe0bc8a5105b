"""The Instant-NGP radiance field (Müller et al. 2022) on nerfkern's encodings.

Architecture (the paper's NeRF network; the defaults are the ``ngp`` preset's sizes)::

    u      = (x - aabb_min) / (aabb_max - aabb_min)                 the scene box -> [0, 1]^3
             (with ``contraction``: (contract((x - centre) / half) + 2) / 4, all space -> [0, 1]^3)
    e(x)   = hash_grid_encoding(u, table [L, T, F], N_0, b)          L * F values
    h      = W_d2 relu(W_d1 e(x))                                    density MLP: one hidden layer
                                                                     of ``width``, 16 outputs
    sigma  = trunc_exp(h_0 + density_bias) * [u in [0, 1]^3]         density >= 0 (0 outside the box,
                                                                     without a contraction)
    s(d)   = spherical_harmonics_encoding(d / |d|, sh_degree)        16 values at degree 4
    c      = sigmoid(W_c3 relu(W_c2 relu(W_c1 [h, s(d)])))           colour MLP: two hidden layers
                                                                     of ``width``

With ``appearance_dim = A > 0`` (nerfstudio nerfacto's per-image appearance embedding), the
field holds a table ``E [n_images, A]`` (``nn.Embedding``, initialised N(0, 1)) and the colour
network's first layer reads ``[h, s(d), E[i]]`` for a sample of image ``i``; views without a
trained embedding (``image_ids=None``: the test views) read the mean of the table's rows
(``appearance_eval="mean"``, nerfacto's default) or zeros (``"zero"``).

All linear layers have no bias (tiny-cuda-nn's fully fused MLPs have none). The colour
network reads all 16 outputs of the density network (the first is the raw log-density), as
in Instant-NGP. The level resolutions are ``N_l = floor(N_0 b^l)`` with
``b = exp(ln(N_max / N_0) / (L - 1))`` (:class:`~nerfkern.HashGridEncoding`); the table is
initialised uniform in ``[-1e-4, 1e-4]``, the linear layers as torch's ``nn.Linear``.

:func:`trunc_exp` is Instant-NGP's "truncated exponential" (also nerfacc's and torch-ngp's):
``exp(x)`` forward, ``grad * exp(clamp(x, -15, 15))`` backward, so one large raw density
cannot blow up the gradient.

As in :class:`~nerfkern.nerf.model.NeRFMLP`, the product ``W_c1 [h, s(d)]`` is evaluated as
``W_c1[:, :16] h + W_c1[:, 16:] s(d)``, so directions ``[..., 1, 3]`` broadcast over the
samples are encoded once per ray. The encodings come from :func:`nerfkern.nerf.backend.ops`:
``"warp"`` runs :func:`nerfkern.hash_grid_encoding` and
:func:`nerfkern.spherical_harmonics_encoding`, ``"torch"`` their twins in
:mod:`nerfkern.reference` (same parameters, same function).
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nerfkern._checks import check_bool, check_choice, check_int, check_real
from nerfkern.hashgrid import HashGridEncoding

from .. import backend as B
from ..bounds import check_aabb
from ..runtime import native_bf16
from .contracted import CONTRACTIONS, contract_of, contracted_unit
from .fused_mlp import relu_mlp, relu_mlp_with_hidden

__all__ = ["NGPField", "trunc_exp", "TRUNC_EXP_CLAMP"]

#: ``trunc_exp``'s backward evaluates ``exp`` at ``x`` clamped to ``[-TRUNC_EXP_CLAMP, TRUNC_EXP_CLAMP]``.
TRUNC_EXP_CLAMP = 15.0


class _TruncExp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        ctx.save_for_backward(x)
        return torch.exp(x)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        (x,) = ctx.saved_tensors
        return grad * torch.exp(x.clamp(-TRUNC_EXP_CLAMP, TRUNC_EXP_CLAMP))


class _GivenEncoding(torch.autograd.Function):
    """The hash-grid encoding ``e`` of ``u`` given (computed earlier without gradients), with
    the op's gradient: the backward is the encoding's own (the Warp op's backward kernels, or
    the twin's autograd graph rebuilt at ``u``), so ``e`` and the gradients are exactly those
    of calling the encoding here."""

    @staticmethod
    def forward(ctx, e: Tensor, u: Tensor, table: Tensor, backend: str, base_resolution: int,
                per_level_scale: float) -> Tensor:
        ctx.save_for_backward(u, table)
        ctx.nk_args = (backend, base_resolution, per_level_scale)
        return e.view_as(e)

    @staticmethod
    def backward(ctx, grad: Tensor):
        u, table = ctx.saved_tensors
        backend, base_resolution, per_level_scale = ctx.nk_args
        needs = [bool(ctx.needs_input_grad[1]), bool(ctx.needs_input_grad[2])]
        grad_u = grad_table = None
        if backend == "warp":
            res = torch.ops.nerfkern.hash_grid_encoding_backward(u, table, base_resolution, per_level_scale, True,
                                                                 grad.contiguous(), needs)
            grad_u = res[0] if needs[0] else None
            grad_table = res[1] if needs[1] else None
        elif any(needs):
            from nerfkern.reference.hashgrid import hash_grid_encoding as twin

            with torch.enable_grad():
                u_, t_ = u.detach().requires_grad_(needs[0]), table.detach().requires_grad_(needs[1])
                wrt = [v for v, need in zip((u_, t_), needs) if need]
                got = list(torch.autograd.grad(twin(u_, t_, base_resolution, per_level_scale), wrt, grad))
            grad_u = got.pop(0) if needs[0] else None
            grad_table = got.pop(0) if needs[1] else None
        return None, grad_u, grad_table, None, None, None


def trunc_exp(x: Tensor) -> Tensor:
    """Truncated exponential: ``exp(x)``; its gradient is ``exp(clamp(x, -15, 15))``
    (Instant-NGP's density activation). First derivatives only."""
    return _TruncExp.apply(x)


class NGPField(B.UsesOps, nn.Module):
    """Instant-NGP's radiance field ``(x, d) -> (rgb, sigma)``; the module docstring gives the
    network.

    Args:
        aabb: the scene box ``(xmin, ymin, zmin, xmax, ymax, zmax)`` the hash grid covers.
        contraction: None (the hash grid covers the box; density 0 outside it), ``"inf"`` or
            ``"l2"``: Mip-NeRF 360's contraction, as :class:`~nerfkern.nerf.fields.HashDensityField`
            applies it (the box mapped onto ``[-1, 1]^3`` by its centre and half-size, then
            :func:`nerfkern.contract` with that norm: every point out to infinity has a
            density, the box keeps half of the grid's resolution per axis).
        n_levels, n_features_per_level, log2_hashmap_size, base_resolution, max_resolution:
            the hash grid's ``L``, ``F``, ``log2 T``, ``N_0`` and ``N_max``
            (:class:`nerfkern.HashGridEncoding`).
        width: hidden width of both MLPs (64).
        sh_degree: bands of the direction encoding, 1..4 (4: 16 values).
        density_bias: added to the raw log-density before ``trunc_exp`` (-1, as nerfacc's
            Instant-NGP field: the initial density is about ``e^-1``).
        backend: ``"warp"`` or ``"torch"`` (:func:`nerfkern.nerf.backend.ops`; switched with
            :func:`~nerfkern.nerf.backend.set_backend`).
        autocast_bf16: run the linear layers under bfloat16 autocast (float32 inputs on
            cpu/cuda); the encodings and the outputs stay float32. ``"auto"``: only on a
            device that multiplies bfloat16 natively (:func:`nerfkern.nerf.runtime.native_bf16`;
            emulated bfloat16 products are many times slower than float32).
        appearance_dim: length of the per-image appearance embedding (0: none).
        n_images: rows of the embedding table: the training images (needed when
            ``appearance_dim > 0``).
        appearance_eval: ``"mean"`` or ``"zero"``: the embedding of views without one.
        fused_mlp: evaluate both MLPs as one autograd node each
            (:func:`~nerfkern.nerf.fields.fused_mlp.relu_mlp`: ReLUs and sigmoid in place, the
            same matrix products), bitwise the same outputs and gradients as the
            ``nn.Sequential`` modules, which hold the weights either way; False: the modules.
            Packed samples only (``x [N, 3]`` with one direction each) and not under bfloat16
            autocast; other calls use the modules.
        reuse_density_mlp: :meth:`density_and_encoding` also hands on the density network's
            hidden activations and outputs (with ``fused_mlp``; see there). They are rows of a
            product over all the points the visibility test evaluated, where recomputing them
            multiplies the kept rows only: the same sums of the same products, but a BLAS may
            order a row's sum by the number of rows (MKL: float64 rows after the last multiple
            of 4, float32 products of at most 3 rows), so the values agree within the dot product's
            rounding, ``|a - b| <= 2 gamma_K sum_k |w_k x_k|`` (``gamma_K = K u / (1 - K u)``),
            and in float32 at more than 3 rows bit for bit (docs/benchmarks.md).

    Shapes: :meth:`forward` takes ``x [..., 3]`` and ``d [..., 3]`` whose leading dims
    broadcast against ``x``'s; it returns ``rgb [..., 3]`` in ``(0, 1)`` and ``sigma [...]``
    ``>= 0`` over ``x``'s leading dims. :meth:`density` gives the same ``sigma`` without the
    colour network. Directions are normalised inside. ``image_ids`` (int64, the shape of
    ``d``'s leading dims) index the appearance embedding when there is one (ignored otherwise).
    """

    #: outputs of the density network (the first is the raw log-density)
    GEO_DIM = 16
    #: :meth:`forward` takes one direction per ray with ``ray_indices`` (the model passes a
    #: sampler's ``Samples.ray_directions`` so; False: the gathered per-sample directions)
    per_ray_directions = True

    def __init__(self, aabb: Sequence[float], *, n_levels: int = 16, n_features_per_level: int = 2,
                 log2_hashmap_size: int = 17, base_resolution: int = 16, max_resolution: float = 512,
                 width: int = 64, sh_degree: int = 4, density_bias: float = -1.0, backend: str = "warp",
                 autocast_bf16: Union[bool, str] = False, contraction: Optional[str] = None,
                 appearance_dim: int = 0, n_images: Optional[int] = None, appearance_eval: str = "mean",
                 fused_mlp: bool = True, reuse_density_mlp: bool = True) -> None:
        super().__init__()
        self.aabb = check_aabb("aabb", aabb)
        self.contraction = check_choice("contraction", contraction, CONTRACTIONS)
        self.encoding = HashGridEncoding(n_levels, n_features_per_level, log2_hashmap_size, base_resolution,
                                         max_resolution=max_resolution)
        self.width = check_int("width", width, ge=1)
        self.sh_degree = check_int("sh_degree", sh_degree, ge=1, le=4)
        self.density_bias = check_real("density_bias", density_bias, finite=True)
        self.autocast_bf16 = check_choice("autocast_bf16", autocast_bf16, (True, False, "auto"))
        self.appearance_dim = check_int("appearance_dim", appearance_dim, ge=0)
        self.appearance_eval = check_choice("appearance_eval", appearance_eval, ("mean", "zero"))
        self.fused_mlp = check_bool("fused_mlp", fused_mlp)
        self.reuse_density_mlp = check_bool("reuse_density_mlp", reuse_density_mlp)
        if self.appearance_dim and n_images is None:
            raise ValueError(f"appearance_dim={appearance_dim} needs n_images (the training images, one embedding each)")
        self.n_images = None if n_images is None else check_int("n_images", n_images, ge=1)
        lo, hi = self.aabb[:3], self.aabb[3:]
        self.register_buffer("box_min", torch.tensor(lo, dtype=torch.float32), persistent=False)
        self.register_buffer("box_size", torch.tensor([b - a for a, b in zip(lo, hi)], dtype=torch.float32),
                             persistent=False)
        self.register_buffer("box_center", torch.tensor([(a + b) / 2 for a, b in zip(lo, hi)], dtype=torch.float32),
                             persistent=False)
        enc_dim = self.encoding.n_output_dims
        self.density_mlp = nn.Sequential(nn.Linear(enc_dim, self.width, bias=False), nn.ReLU(),
                                         nn.Linear(self.width, self.GEO_DIM, bias=False))
        self.color_in = nn.Linear(self.GEO_DIM + self.sh_degree**2 + self.appearance_dim, self.width, bias=False)
        self.color_mlp = nn.Sequential(nn.Linear(self.width, self.width, bias=False), nn.ReLU(),
                                       nn.Linear(self.width, 3, bias=False))
        if self.appearance_dim:  # created last: without it, the other parameters draw the same initial values
            self.appearance = nn.Embedding(self.n_images, self.appearance_dim)
        self.ops = B.ops(backend)
        self.backend_changed()

    def backend_changed(self) -> None:
        self.encoding.backend = self.ops.name  # the HashGridEncoding module, called on its own, agrees
        self._contract = contract_of(self.ops.name)

    def extra_repr(self) -> str:
        c = f", contraction={self.contraction!r}" if self.contraction is not None else ""
        if self.appearance_dim:
            c += f", appearance={self.n_images}x{self.appearance_dim} ({self.appearance_eval} for other views)"
        return (f"aabb={self.aabb}{c}, width={self.width}, sh_degree={self.sh_degree}, "
                f"density_bias={self.density_bias}, backend={self.backend}")

    def unit_positions(self, x: Tensor) -> Tensor:
        """``x [..., 3]`` in the hash grid's coordinates (``[0, 1]^3`` for the points it covers:
        the box, or all space with a contraction)."""
        if self.contraction is None:
            return (x - self.box_min.to(x.dtype)) / self.box_size.to(x.dtype)
        v = (x - self.box_center.to(x.dtype)) / (0.5 * self.box_size.to(x.dtype))  # the box -> [-1, 1]^3
        return contracted_unit(self._contract, v, self.contraction)

    # ------------------------------------------------------------------ pieces
    def _autocast(self, x: Tensor) -> bool:
        if self.autocast_bf16 is False or x.device.type not in ("cpu", "cuda") or x.dtype != torch.float32:
            return False
        return self.autocast_bf16 is True or native_bf16(x.device)

    def _unit(self, x: Tensor) -> Tensor:
        """The hash grid's input ``[N, 3]`` at points ``x [..., 3]``."""
        if x.shape[-1] != 3:
            raise ValueError(f"x must have shape [..., 3], got {list(x.shape)}")
        u = self.unit_positions(x).reshape(-1, 3)
        if self.contraction is not None:  # rounding at infinity: keep the grid's input in the cube
            u = u.clamp(0.0, 1.0)
        return u.contiguous()

    def _encode(self, u: Tensor, encoding: Optional[Tensor]) -> Tensor:
        enc = self.encoding
        if encoding is None:
            return self.ops.hash_grid_encoding(u, enc.table, enc.base_resolution, enc.per_level_scale)
        if encoding.shape != (u.shape[0], enc.n_output_dims) or encoding.dtype != u.dtype:
            raise ValueError(f"encoding must be [{u.shape[0]}, {enc.n_output_dims}] {u.dtype} (the encoding of x), "
                             f"got {list(encoding.shape)} {encoding.dtype}")
        if not torch.is_grad_enabled() or not (u.requires_grad or enc.table.requires_grad):
            return encoding
        return _GivenEncoding.apply(encoding, u, enc.table, self.ops.name, enc.base_resolution, enc.per_level_scale)

    def _geo(self, x: Tensor, encoding: Optional[Union[Tensor, Tuple[Tensor, ...]]] = None) -> Tuple[Tensor, Tensor]:
        """``(h [..., 16], sigma [...])`` at points ``x [..., 3]``."""
        h, sigma, _ = self._geo_encoded(x, encoding)
        return h, sigma

    def _geo_encoded(self, x: Tensor, encoding: Optional[Union[Tensor, Tuple[Tensor, ...]]] = None,
                     hand_on: bool = False) -> Tuple[Tensor, Tensor, Tensor]:
        """``(h, sigma, e)``; with ``hand_on`` (and the fused MLPs), ``e`` is the tuple
        ``(e, hidden, h)`` of :meth:`density_and_encoding`."""
        lead = x.shape[:-1]
        u = self._unit(x)
        given = None
        if isinstance(encoding, tuple):  # the encoding and the density network's values at x
            n = u.shape[0]
            if len(encoding) != 3 or tuple(encoding[1].shape) != (n, self.width) or \
                    tuple(encoding[2].shape) != (n, self.GEO_DIM):
                raise ValueError(f"encoding as a tuple must be (e [{n}, {self.encoding.n_output_dims}], hidden "
                                 f"[{n}, {self.width}], h [{n}, {self.GEO_DIM}]) (density_and_encoding's rows), got "
                                 f"{[list(t.shape) for t in encoding]}")
            encoding, hidden, h = encoding
            given = ((hidden,), h)
        e = self._encode(u, encoding)
        if self._autocast(x):
            with torch.autocast(x.device.type, dtype=torch.bfloat16):
                h = self.density_mlp(e.to(torch.bfloat16)).float()
        elif given is not None or (hand_on and self.fused_mlp):
            h, hidden = relu_mlp_with_hidden([e], self.density_mlp[0].weight, [self.density_mlp[2].weight],
                                             given=given)
            if given is None:
                e = (e, hidden[0], h)
        elif self.fused_mlp:
            h = relu_mlp([e], self.density_mlp[0].weight, [self.density_mlp[2].weight])
        else:
            h = self.density_mlp(e)
        inside = ((u >= 0) & (u <= 1)).all(dim=-1)
        sigma = trunc_exp(h[:, 0] + self.density_bias) * inside.to(h.dtype)
        return h.reshape(*lead, self.GEO_DIM), sigma.reshape(lead), e

    def density(self, x: Tensor) -> Tensor:
        """``sigma [...]`` at points ``x [..., 3]`` (the density network only; equal to
        :meth:`forward`'s ``sigma``), e.g. to update an occupancy grid."""
        return self._geo(x)[1]

    def density_and_encoding(self, x: Tensor) -> Tuple[Tensor, Union[Tensor, Tuple[Tensor, Tensor, Tensor]]]:
        """``(sigma [...], encoding [N, L*F])`` at points ``x [..., 3]``: :meth:`density` and
        the hash-grid encoding it computed (``N`` = the points, flattened). Rows of the
        encoding, passed to :meth:`forward` at the same points while the table is unchanged,
        spare it the encoding's forward (the occupancy-grid sampler's visibility test hands
        them on to the training pass). With ``reuse_density_mlp`` (and ``fused_mlp``, float
        linear layers) the encoding is the tuple ``(e [N, L*F], hidden [N, width], h [N, 16])``:
        also the density network's hidden activations and outputs, so that :meth:`forward`
        runs neither the encoding's nor the density network's forward again."""
        _, sigma, e = self._geo_encoded(x, hand_on=self.reuse_density_mlp)
        return sigma, e

    def appearance_of(self, image_ids: Optional[Tensor]) -> Optional[Tensor]:
        """The appearance embeddings ``[..., appearance_dim]`` of ``image_ids`` (int64 ``[...]``),
        or, for ``None``, the one vector ``[appearance_dim]`` of views without an embedding
        (``appearance_eval``: the mean of the table's rows, or zeros); None without an embedding."""
        if not self.appearance_dim:
            return None
        table = self.appearance.weight
        if image_ids is None:
            return table.mean(dim=0) if self.appearance_eval == "mean" else table.new_zeros(self.appearance_dim)
        return self.appearance(image_ids)

    def forward(self, x: Tensor, d: Tensor, image_ids: Optional[Tensor] = None,
                encoding: Optional[Union[Tensor, Tuple[Tensor, ...]]] = None,
                ray_indices: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
        """``rgb [..., 3]`` and ``sigma [...]`` at points ``x [..., 3]`` seen along ``d`` (from
        the images ``image_ids``, when the field has an appearance embedding).

        ``encoding``: the hash-grid encoding of ``x`` computed already (``[N, L*F]``, the rows
        of :meth:`density_and_encoding` at these points, with the current table), used instead
        of encoding ``x`` again; the gradients (table, ``x``) are the encoding's own backward at
        ``x``. Or that method's tuple ``(e, hidden, h)`` (rows of each, with the current table
        and weights): the density network's values are used as they are, with its backward
        (:func:`~nerfkern.nerf.fields.fused_mlp.relu_mlp_with_hidden`). The caller vouches that
        it is the encoding of ``x``: it is not checked (only the shapes).

        ``ray_indices`` (int64 ``[N]``, packed samples ``x [N, 3]``): ``d [R, 3]`` holds one
        direction per ray and sample ``i`` is seen along ``d[ray_indices[i]]``; the directions
        are normalised and encoded once per ray and the encodings' rows gathered, which gives
        the values of passing the gathered directions ``d[ray_indices]`` bit for bit (each
        row is normalised and encoded on its own). ``image_ids`` are then per sample (``[N]``)."""
        if d.shape[-1] != 3:
            raise ValueError(f"d must have shape [..., 3], got {list(d.shape)}")
        if ray_indices is not None:
            if not isinstance(ray_indices, Tensor) or ray_indices.dtype != torch.int64:
                raise TypeError(f"ray_indices must be an int64 tensor, got "
                                f"{ray_indices.dtype if isinstance(ray_indices, Tensor) else type(ray_indices).__name__}")
            if x.dim() != 2 or d.dim() != 2 or tuple(ray_indices.shape) != (x.shape[0],):
                raise ValueError(f"with ray_indices, x must be [N, 3], d [R, 3] and ray_indices [N], got "
                                 f"{list(x.shape)}, {list(d.shape)} and {list(ray_indices.shape)}")
        a = None
        if self.appearance_dim:
            if image_ids is not None:
                if not isinstance(image_ids, Tensor) or image_ids.dtype != torch.int64:
                    raise TypeError(f"image_ids must be an int64 tensor, got "
                                    f"{image_ids.dtype if isinstance(image_ids, Tensor) else type(image_ids).__name__}")
                lead = tuple(d.shape[:-1]) if ray_indices is None else tuple(x.shape[:1])
                if tuple(image_ids.shape) != lead:
                    whose = "d's" if ray_indices is None else "the samples'"
                    raise ValueError(f"image_ids must have {whose} leading shape {list(lead)}, "
                                     f"got {list(image_ids.shape)}")
            a = self.appearance_of(image_ids)
        h, sigma = self._geo(x, encoding)
        d_unit = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp_min(1e-12)
        s = self.ops.spherical_harmonics_encoding(d_unit.reshape(-1, 3).contiguous(), self.sh_degree)
        if ray_indices is None:
            s = s.reshape(*d.shape[:-1], self.sh_degree**2)
        else:  # one encoding per ray, its rows gathered for the samples
            s = s.index_select(0, ray_indices)
        w = self.color_in.weight
        if self._autocast(x):
            with torch.autocast(x.device.type, dtype=torch.bfloat16):
                rgb = self._color(h.to(torch.bfloat16), s.to(torch.bfloat16), w,
                                  None if a is None else a.to(torch.bfloat16))
            return rgb.float(), sigma
        return self._color(h, s, w, a), sigma

    def _color(self, h: Tensor, s: Tensor, w: Tensor, a: Optional[Tensor] = None) -> Tensor:
        # W [h, s(d)] == W_h h + W_s s(d), the direction term once per direction given
        packed = h.dim() == 2 and s.dim() == 2 and s.shape[0] == h.shape[0] and \
            (a is None or a.shape[:-1] == h.shape[:1])  # one direction (and embedding) per row
        if self.fused_mlp and packed and h.dtype != torch.bfloat16:
            return relu_mlp([h, s] if a is None else [h, s, a], w,
                            [self.color_mlp[0].weight, self.color_mlp[2].weight], sigmoid=True)
        if a is None:
            hidden = F.relu(F.linear(h, w[:, :self.GEO_DIM]) + F.linear(s, w[:, self.GEO_DIM:]))
        else:  # W [h, s(d), a] == W_h h + W_s s(d) + W_a a, the appearance term once per ray (or once)
            n_sh = self.sh_degree**2
            hidden = F.relu(F.linear(h, w[:, :self.GEO_DIM]) + F.linear(s, w[:, self.GEO_DIM:self.GEO_DIM + n_sh])
                            + F.linear(a, w[:, self.GEO_DIM + n_sh:]))
        return torch.sigmoid(self.color_mlp(hidden))
