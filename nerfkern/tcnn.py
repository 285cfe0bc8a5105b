"""A tiny-cuda-nn-shaped front on nerfkern's encodings: ``Encoding``, ``Network``,
``NetworkWithInputEncoding`` taking tiny-cuda-nn's configuration dicts, on the CPU or CUDA.

Code written for ``tinycudann`` (nerfstudio's fields, torch-ngp) runs with ``import
nerfkern.tcnn as tcnn``, or unchanged after :func:`install` (which registers this module as
``tinycudann``)::

    import nerfkern.tcnn as tcnn
    enc = tcnn.Encoding(3, {"otype": "HashGrid", "n_levels": 16, "n_features_per_level": 2,
                            "log2_hashmap_size": 19, "base_resolution": 16, "per_level_scale": 1.38})
    net = tcnn.Network(enc.n_output_dims, 16, {"otype": "FullyFusedMLP", "activation": "ReLU",
                                               "output_activation": "None", "n_neurons": 64,
                                               "n_hidden_layers": 1})
    y = net(enc(x))          # x [N, 3] in [0, 1]

Like tiny-cuda-nn's modules, each module holds all of its parameters in one flat
``nn.Parameter`` ``params`` (a ``NetworkWithInputEncoding`` stores the network's first, then
the encoding's), and ``forward`` reads them through views, so an optimiser sees one tensor
and ``params`` can be saved and restored as tiny-cuda-nn users do. Encodings:

* ``"HashGrid"`` / ``"Grid"`` (``type: "Hash"``, linear interpolation, 3 input dims):
  :func:`nerfkern.hash_grid_encoding`, inputs in ``[0, 1]`` (clamped), table
  ``[n_levels, 2**log2_hashmap_size, n_features_per_level]`` initialised uniform in
  ``[-1e-4, 1e-4]``. Keys: ``n_levels`` (16) or ``n_features``, ``n_features_per_level``
  (2), ``log2_hashmap_size`` (19), ``base_resolution`` (16), ``per_level_scale`` (2.0).
* ``"SphericalHarmonics"`` (``degree`` 1..4, default 4; 3 input dims): inputs in ``[0, 1]``,
  mapped to ``2 x - 1`` as tiny-cuda-nn does, then :func:`nerfkern.spherical_harmonics_encoding`.
* ``"Frequency"`` (``n_frequencies``, default 12): tiny-cuda-nn's layout, per input dim
  ``sin(pi x), cos(pi x), sin(2 pi x), cos(2 pi x), ...`` (dims one after another), from
  :func:`nerfkern.positional_encoding` (whose layout groups by frequency), permuted.
* ``"Identity"`` (``scale`` 1, ``offset`` 0): ``x * scale + offset``.
* ``"Composite"`` (``nested``, each with ``n_dims_to_encode``; at most one may omit it and
  takes the remaining dims): the nested encodings of consecutive dims, concatenated.

Networks (``"FullyFusedMLP"``, ``"CutlassMLP"``, ``"MLP"``): plain torch matrix products
without biases (as tiny-cuda-nn's), ``n_hidden_layers`` hidden layers of ``n_neurons``
(any width), ``activation`` between them and ``output_activation`` after the last,
weights initialised Xavier-uniform (``seed`` gives a reproducible draw).

Where the numbers differ from tiny-cuda-nn (no fp16, no half-cell offset, no padding, the
hash grid's per-level resolutions and parameter count), see ``docs_tcnn_section.md`` /
the README section "tiny-cuda-nn front": checkpoints do not load bit-for-bit.
"""

from __future__ import annotations

import math
import sys
import warnings
from typing import Callable, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nerfkern import _checks as C
from nerfkern.encoding import positional_encoding
from nerfkern.harmonics import spherical_harmonics_encoding
from nerfkern.hashgrid import MAX_RESOLUTION, hash_grid_encoding, level_resolutions

__all__ = ["Encoding", "Network", "NetworkWithInputEncoding", "Module", "free_temporary_memory",
           "supports_jit_fusion", "install"]

#: tiny-cuda-nn's ``K_ACT``: Softplus and Squareplus act on ``10 x`` and divide by 10.
K_ACT = 10.0


def install() -> None:
    """Register this module as ``tinycudann`` in ``sys.modules``, so that code which does
    ``import tinycudann as tcnn`` (nerfstudio's ``nerfstudio.utils.external``) gets it. Call
    it before that code is imported."""
    sys.modules["tinycudann"] = sys.modules[__name__]


def free_temporary_memory() -> None:
    """tiny-cuda-nn frees its scratch buffers here; nerfkern keeps none (a no-op)."""


def supports_jit_fusion() -> bool:
    """tiny-cuda-nn's JIT fusion is not available (False)."""
    return False


# ------------------------------------------------------------------------- config helpers


def _otype(config, what: str) -> str:
    if not isinstance(config, dict):
        raise TypeError(f"{what} must be a dict, got {type(config).__name__}")
    otype = config.get("otype")
    if not isinstance(otype, str):
        raise ValueError(f"{what} needs an 'otype' string, got {otype!r}")
    return otype.lower()


def _int(config: dict, key: str, default: int, what: str, **bounds) -> int:
    return C.check_int(f"{what}['{key}']", config.get(key, default), **bounds)


def _real(config: dict, key: str, default: float, what: str, **bounds) -> float:
    return C.check_real(f"{what}['{key}']", config.get(key, default), finite=True, **bounds)


def _only(config: dict, key: str, default: str, allowed: tuple, what: str) -> None:
    value = config.get(key, default)
    if not isinstance(value, str) or value.lower() not in tuple(a.lower() for a in allowed):
        raise ValueError(f"{what}['{key}'] = {value!r} is not supported by nerfkern.tcnn (supported: {allowed})")


# ------------------------------------------------------------------------- encodings


class _Component:
    """One encoding or network: dims in and out, its parameter blocks (sizes, in ``params``
    order), how to initialise and apply them. ``apply`` and ``init_params`` get the blocks as a
    list of 1-D tensors (pieces of one ``split`` of ``params``: the backward writes the
    gradient of ``params`` once)."""

    n_input_dims: int
    n_output_dims: int

    def sizes(self) -> list:
        return []

    @property
    def n_params(self) -> int:
        return sum(self.sizes())

    def init_params(self, blocks: list, generator: torch.Generator) -> None:
        pass

    def apply(self, x: Tensor, blocks: list) -> Tensor:
        raise NotImplementedError

    def hyperparams(self) -> dict:
        return {}


class _HashGrid(_Component):
    def __init__(self, n_dims: int, config: dict, what: str) -> None:
        if n_dims != 3:
            raise ValueError(f"{what}: nerfkern's HashGrid encodes 3 dims, got n_dims_to_encode={n_dims}")
        _only(config, "type", "Hash", ("Hash",), what)
        _only(config, "interpolation", "Linear", ("Linear",), what)
        _only(config, "hash", "CoherentPrime", ("CoherentPrime",), what)
        if config.get("stochastic_interpolation", False):
            raise ValueError(f"{what}['stochastic_interpolation'] is not supported by nerfkern.tcnn")
        self.n_features_per_level = _int(config, "n_features_per_level", 2, what, ge=1)
        if "n_features" in config or "n_grid_features" in config:
            if "n_levels" in config:
                raise ValueError(f"{what}: give n_features or n_levels, not both (one determines the other)")
            key = "n_features" if "n_features" in config else "n_grid_features"
            self.n_levels = _int(config, key, 0, what, ge=1) // self.n_features_per_level
        else:
            self.n_levels = _int(config, "n_levels", 16, what, ge=1)
        if self.n_levels < 1:
            raise ValueError(f"{what}: n_features must be at least n_features_per_level")
        self.log2_hashmap_size = _int(config, "log2_hashmap_size", 19, what, ge=0, le=30)
        self.base_resolution = _int(config, "base_resolution", 16, what, ge=1, le=MAX_RESOLUTION)
        self.per_level_scale = _real(config, "per_level_scale", 2.0, what, gt=0)
        for level, r in enumerate(level_resolutions(self.n_levels, self.base_resolution, self.per_level_scale)):
            if not 1 <= r <= MAX_RESOLUTION:
                raise ValueError(f"{what}: level {level} would have resolution {r}; every level needs "
                                 f"1 <= N_l <= 2**30")
        self.shape = (self.n_levels, 2**self.log2_hashmap_size, self.n_features_per_level)
        self.n_input_dims = 3
        self.n_output_dims = self.n_levels * self.n_features_per_level

    def sizes(self) -> list:
        return [math.prod(self.shape)]

    def init_params(self, blocks: list, generator: torch.Generator) -> None:
        (table,) = blocks
        table.copy_((torch.rand(table.shape, generator=generator, dtype=torch.float64) * 2 - 1) * 1e-4)

    def apply(self, x: Tensor, blocks: list) -> Tensor:
        (table,) = blocks
        return hash_grid_encoding(x, table.view(self.shape), self.base_resolution, self.per_level_scale)

    def hyperparams(self) -> dict:
        return {"otype": "HashGrid", "n_levels": self.n_levels, "n_features_per_level": self.n_features_per_level,
                "log2_hashmap_size": self.log2_hashmap_size, "base_resolution": self.base_resolution,
                "per_level_scale": self.per_level_scale}


class _SphericalHarmonics(_Component):
    def __init__(self, n_dims: int, config: dict, what: str) -> None:
        if n_dims != 3:
            raise ValueError(f"{what}: SphericalHarmonics encodes 3 dims, got n_dims_to_encode={n_dims}")
        self.degree = _int(config, "degree", 4, what, ge=1, le=4)
        self.n_input_dims = 3
        self.n_output_dims = self.degree**2

    def apply(self, x: Tensor, blocks: list) -> Tensor:
        return spherical_harmonics_encoding(x * 2.0 - 1.0, self.degree)

    def hyperparams(self) -> dict:
        return {"otype": "SphericalHarmonics", "degree": self.degree}


class _Frequency(_Component):
    def __init__(self, n_dims: int, config: dict, what: str) -> None:
        self.n_frequencies = _int(config, "n_frequencies", 12, what, ge=0, le=60)
        self.n_input_dims = n_dims
        self.n_output_dims = n_dims * 2 * self.n_frequencies

    def apply(self, x: Tensor, blocks: list) -> Tensor:
        n, dims = x.shape
        if self.n_frequencies == 0:
            return x.new_zeros((n, 0))
        # nerfkern: [k][sin|cos][d]; tiny-cuda-nn: [d][k][sin|cos]
        enc = positional_encoding(x, self.n_frequencies, include_input=False)
        return enc.view(n, self.n_frequencies, 2, dims).permute(0, 3, 1, 2).reshape(n, self.n_output_dims)

    def hyperparams(self) -> dict:
        return {"otype": "Frequency", "n_frequencies": self.n_frequencies}


class _Identity(_Component):
    def __init__(self, n_dims: int, config: dict, what: str) -> None:
        self.scale = _real(config, "scale", 1.0, what)
        self.offset = _real(config, "offset", 0.0, what)
        self.n_input_dims = self.n_output_dims = n_dims

    def apply(self, x: Tensor, blocks: list) -> Tensor:
        return x * self.scale + self.offset

    def hyperparams(self) -> dict:
        return {"otype": "Identity", "scale": self.scale, "offset": self.offset}


class _Composite(_Component):
    def __init__(self, n_dims: int, config: dict, what: str) -> None:
        nested = config.get("nested")
        if not isinstance(nested, (list, tuple)) or not nested:
            raise ValueError(f"{what}: Composite needs a non-empty list 'nested'")
        _only(config, "reduction", "Concatenation", ("Concatenation",), what)
        for i, sub in enumerate(nested):
            if isinstance(sub, dict) and "dims_to_encode_begin" in sub:
                raise ValueError(f"{what}['nested'][{i}]['dims_to_encode_begin'] is not supported by nerfkern.tcnn")
        given = [_int(sub, "n_dims_to_encode", 0, f"{what}['nested'][{i}]", ge=0) if isinstance(sub, dict)
                 and "n_dims_to_encode" in sub else None for i, sub in enumerate(nested)]
        if sum(g is None for g in given) > 1:
            raise ValueError(f"{what}: at most one nested encoding may leave 'n_dims_to_encode' unspecified")
        used = sum(g for g in given if g is not None)
        if used > n_dims:
            raise ValueError(f"{what}: the nested encodings encode {used} dims, more than the {n_dims} given")
        self.parts = []  # (first dim, component)
        start = 0
        for i, (sub, dims) in enumerate(zip(nested, given)):
            dims = n_dims - used if dims is None else dims
            if dims > 0:
                self.parts.append((start, _make_encoding(dims, sub, f"{what}['nested'][{i}]")))
            start += dims
        self.n_input_dims = n_dims
        self.n_output_dims = sum(c.n_output_dims for _, c in self.parts)

    def sizes(self) -> list:
        return [n for _, c in self.parts for n in c.sizes()]

    def _split(self, blocks: list):
        i = 0
        for start, comp in self.parts:
            k = len(comp.sizes())
            yield start, comp, blocks[i: i + k]
            i += k

    def init_params(self, blocks: list, generator: torch.Generator) -> None:
        for _, comp, b in self._split(blocks):
            comp.init_params(b, generator)

    def apply(self, x: Tensor, blocks: list) -> Tensor:
        outs = [comp.apply(x[:, start: start + comp.n_input_dims].contiguous(), b)
                for start, comp, b in self._split(blocks)]
        return torch.cat(outs, dim=1) if outs else x.new_zeros((x.shape[0], 0))

    def hyperparams(self) -> dict:
        return {"otype": "Composite", "nested": [dict(c.hyperparams(), n_dims_to_encode=c.n_input_dims)
                                                 for _, c in self.parts]}


_ENCODINGS = {"hashgrid": _HashGrid, "grid": _HashGrid, "sphericalharmonics": _SphericalHarmonics,
              "frequency": _Frequency, "identity": _Identity, "composite": _Composite}


def _make_encoding(n_dims: int, config, what: str = "encoding_config") -> _Component:
    otype = _otype(config, what)
    cls = _ENCODINGS.get(otype)
    if cls is None:
        supported = ("HashGrid", "Grid", "SphericalHarmonics", "Frequency", "Identity", "Composite")
        raise ValueError(f"{what}: encoding {config['otype']!r} is not supported by nerfkern.tcnn "
                         f"(supported: {supported})")
    return cls(n_dims, config, what)


# --------------------------------------------------------------------------- networks


def _squareplus(x: Tensor) -> Tensor:
    v = K_ACT * x
    return 0.5 * (v + torch.sqrt(v * v + 4.0)) / K_ACT


def _leaky_relu(x: Tensor) -> Tensor:
    return F.leaky_relu(x, 0.01)


def _softplus(x: Tensor) -> Tensor:
    return F.softplus(x, beta=K_ACT)


_ACTIVATIONS: dict = {
    "none": None, "relu": torch.relu, "leakyrelu": _leaky_relu, "silu": F.silu, "exponential": torch.exp,
    "sine": torch.sin, "sigmoid": torch.sigmoid, "squareplus": _squareplus, "softplus": _softplus,
    "tanh": torch.tanh,
}


def _activation(name, what: str) -> Optional[Callable]:
    if not isinstance(name, str) or name.lower() not in _ACTIVATIONS:
        raise ValueError(f"{what} = {name!r} is not a tiny-cuda-nn activation "
                         "(None, ReLU, LeakyReLU, SiLU, Exponential, Sine, Sigmoid, Squareplus, Softplus, Tanh)")
    return _ACTIVATIONS[name.lower()]


class _MLP(_Component):
    """tiny-cuda-nn's MLP: ``n_hidden_layers`` layers of ``n_neurons``, no biases; one block
    per weight matrix ``[out, in]`` (row-major, as tiny-cuda-nn stores them)."""

    def __init__(self, n_input_dims: int, n_output_dims: int, config, what: str = "network_config") -> None:
        otype = _otype(config, what)
        if otype not in ("fullyfusedmlp", "cutlassmlp", "mlp", "megakernelmlp"):
            raise ValueError(f"{what}: network {config['otype']!r} is not supported by nerfkern.tcnn "
                             "(supported: FullyFusedMLP, CutlassMLP, MLP)")
        width = _int(config, "n_neurons", 128, what, ge=1)
        n_hidden = _int(config, "n_hidden_layers", 5, what, ge=0)
        self.activation = _activation(config.get("activation", "ReLU"), f"{what}['activation']")
        self.output_activation = _activation(config.get("output_activation", "None"),
                                             f"{what}['output_activation']")
        dims = [n_input_dims] + [width] * n_hidden + [n_output_dims]
        self.shapes = [(dims[i + 1], dims[i]) for i in range(len(dims) - 1)]  # (out, in), row-major
        self.n_input_dims, self.n_output_dims = n_input_dims, n_output_dims
        self.config = {"otype": config["otype"], "n_neurons": width, "n_hidden_layers": n_hidden,
                       "activation": config.get("activation", "ReLU"),
                       "output_activation": config.get("output_activation", "None")}

    def sizes(self) -> list:
        return [o * i for o, i in self.shapes]

    def init_params(self, blocks: list, generator: torch.Generator) -> None:
        for block, (out_dim, in_dim) in zip(blocks, self.shapes):
            bound = math.sqrt(6.0 / (out_dim + in_dim))
            block.copy_((torch.rand(block.shape, generator=generator, dtype=torch.float64) * 2 - 1) * bound)

    def apply(self, x: Tensor, blocks: list) -> Tensor:
        h = x
        for i, (block, shape) in enumerate(zip(blocks, self.shapes)):
            h = F.linear(h, block.view(shape))
            act = self.output_activation if i == len(self.shapes) - 1 else self.activation
            if act is not None:
                h = act(h)
        return h


# ---------------------------------------------------------------------------- modules


def _param_dtype(dtype) -> torch.dtype:
    if dtype is None or dtype == torch.float32:
        return torch.float32
    if dtype == torch.float16:
        warnings.warn("nerfkern.tcnn has no fp16: parameters and outputs are float32", stacklevel=3)
        return torch.float32
    if dtype == torch.float64:
        return torch.float64
    raise ValueError(f"Encoding supports float32 (and float64; float16 runs as float32), got {dtype}")


class Module(nn.Module):
    """Base of the tiny-cuda-nn modules: one flat ``params`` parameter, ``n_input_dims``,
    ``n_output_dims``, ``seed``, ``dtype``; ``forward`` takes ``[batch, n_input_dims]``
    (cast to the parameters' dtype and device) and returns ``[batch, n_output_dims]``."""

    def _setup(self, parts: list, seed, dtype: torch.dtype) -> None:
        """``parts``: the components whose blocks make up ``params``, in order."""
        self.seed = C.check_int("seed", seed)
        self.dtype = dtype
        self._parts = parts
        self._sizes = [n for part in parts for n in part.sizes()]
        self.params = nn.Parameter(torch.empty((sum(self._sizes),), dtype=dtype))
        generator = torch.Generator().manual_seed(self.seed)
        with torch.no_grad():
            for part, blocks in zip(parts, self._blocks(self.params)):
                part.init_params(blocks, generator)

    def _blocks(self, params: Tensor) -> list:
        """``params`` split into each part's list of blocks (one ``split``: one gradient copy)."""
        pieces = list(params.split(self._sizes)) if self._sizes else []
        out, i = [], 0
        for part in self._parts:
            k = len(part.sizes())
            out.append(pieces[i: i + k])
            i += k
        return out

    def _forward(self, x: Tensor, blocks: list) -> Tensor:
        raise NotImplementedError

    def forward(self, x: Tensor) -> Tensor:
        if not isinstance(x, Tensor):
            raise TypeError(f"x must be a torch.Tensor, got {type(x).__name__}")
        if x.dim() != 2 or x.shape[1] != self.n_input_dims:
            raise ValueError(f"x must have shape [batch, {self.n_input_dims}], got {C.shape_str(x)}")
        x = x.to(device=self.params.device, dtype=self.params.dtype)
        return self._forward(x, self._blocks(self.params))

    def extra_repr(self) -> str:
        return (f"n_input_dims={self.n_input_dims}, n_output_dims={self.n_output_dims}, seed={self.seed}, "
                f"dtype={self.dtype}, n_params={self.params.numel()}")


class Encoding(Module):
    """An input encoding (``encoding_config``: see the module docstring), ``[batch, n_input_dims]
    -> [batch, n_output_dims]``.

    Args:
        n_input_dims: dims of the input.
        encoding_config: tiny-cuda-nn's encoding dict.
        seed: seed of the parameter initialisation (1337, as tiny-cuda-nn's default).
        dtype: of the parameters and the output: None or float32 (float16 runs as float32,
            with a warning; float64 is accepted too).
    """

    def __init__(self, n_input_dims: int, encoding_config: dict, seed: int = 1337, dtype=None) -> None:
        super().__init__()
        self.n_input_dims = C.check_int("n_input_dims", n_input_dims, ge=1)
        self.encoding_config = encoding_config
        self._encoding = _make_encoding(self.n_input_dims, encoding_config)
        self.n_output_dims = self._encoding.n_output_dims
        self._setup([self._encoding], seed, _param_dtype(dtype))

    def _forward(self, x, blocks) -> Tensor:
        return self._encoding.apply(x, blocks[0])


class Network(Module):
    """A tiny-cuda-nn MLP (``network_config``), ``[batch, n_input_dims] -> [batch, n_output_dims]``, float32."""

    def __init__(self, n_input_dims: int, n_output_dims: int, network_config: dict, seed: int = 1337) -> None:
        super().__init__()
        self.n_input_dims = C.check_int("n_input_dims", n_input_dims, ge=1)
        self.n_output_dims = C.check_int("n_output_dims", n_output_dims, ge=1)
        self.network_config = network_config
        self._network = _MLP(self.n_input_dims, self.n_output_dims, network_config)
        self._setup([self._network], seed, torch.float32)

    def _forward(self, x, blocks) -> Tensor:
        return self._network.apply(x, blocks[0])


class NetworkWithInputEncoding(Module):
    """An encoding followed by an MLP in one module; ``params`` holds the network's parameters
    first, then the encoding's (tiny-cuda-nn's order)."""

    def __init__(self, n_input_dims: int, n_output_dims: int, encoding_config: dict, network_config: dict,
                 seed: int = 1337) -> None:
        super().__init__()
        self.n_input_dims = C.check_int("n_input_dims", n_input_dims, ge=1)
        self.n_output_dims = C.check_int("n_output_dims", n_output_dims, ge=1)
        self.encoding_config = encoding_config
        self.network_config = network_config
        self._encoding = _make_encoding(self.n_input_dims, encoding_config)
        self._network = _MLP(self._encoding.n_output_dims, self.n_output_dims, network_config)
        self._setup([self._network, self._encoding], seed, torch.float32)

    def _forward(self, x, blocks) -> Tensor:
        net, enc = blocks
        return self._network.apply(self._encoding.apply(x, enc), net)
