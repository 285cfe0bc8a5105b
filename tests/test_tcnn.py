"""nerfkern.tcnn: tiny-cuda-nn's config dicts, flat params, layouts, input conventions, and code
written for tinycudann (nerfstudio's field components) running on it."""

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

import nerfkern
import nerfkern.tcnn as tcnn

HASH = {"otype": "HashGrid", "n_levels": 4, "n_features_per_level": 2, "log2_hashmap_size": 10,
        "base_resolution": 4, "per_level_scale": 2.0}
MLP = {"otype": "FullyFusedMLP", "activation": "ReLU", "output_activation": "None", "n_neurons": 16,
       "n_hidden_layers": 2}


def _x(n, dims=3, seed=0):
    return torch.rand(n, dims, generator=torch.Generator().manual_seed(seed))


# ---------------------------------------------------------------------------- encodings


def test_hash_grid_uses_a_view_of_params():
    enc = tcnn.Encoding(3, HASH)
    assert enc.n_input_dims == 3 and enc.n_output_dims == 8
    assert [name for name, _ in enc.named_parameters()] == ["params"] and enc.params.shape == (4 * 1024 * 2,)
    assert enc.params.abs().max() <= 1e-4 and enc.params.abs().max() > 9e-5
    x = _x(50)
    y = enc(x)
    assert y.dtype == torch.float32 and y.shape == (50, 8)
    assert torch.equal(y, nerfkern.hash_grid_encoding(x, enc.params.view(4, 1024, 2), 4, 2.0))
    cot = torch.randn(50, 8)
    (g,) = torch.autograd.grad(y, enc.params, cot)
    table = enc.params.detach().view(4, 1024, 2).clone().requires_grad_()
    (want,) = torch.autograd.grad(nerfkern.hash_grid_encoding(x, table, 4, 2.0), table, cot)
    assert torch.equal(g, want.reshape(-1))
    with torch.no_grad():
        enc.params.view(4, 1024, 2)[0].add_(1.0)  # the forward reads the parameter itself
    assert not torch.equal(enc(x), y)


def test_hash_grid_defaults_and_n_features():
    enc = tcnn.Encoding(3, {"otype": "Grid", "type": "Hash", "log2_hashmap_size": 8})
    assert enc.n_output_dims == 32 and enc.params.numel() == 16 * 256 * 2  # 16 levels, F = 2
    assert enc._encoding.per_level_scale == 2.0 and enc._encoding.base_resolution == 16
    enc = tcnn.Encoding(3, {"otype": "hashgrid", "n_features": 8, "n_features_per_level": 4, "log2_hashmap_size": 6,
                            "base_resolution": 2, "per_level_scale": np.float64(1.5)})
    assert enc.n_output_dims == 8 and enc._encoding.n_levels == 2


def test_spherical_harmonics_maps_unit_cube_inputs():
    enc = tcnn.Encoding(3, {"otype": "SphericalHarmonics", "degree": 4})
    assert enc.n_output_dims == 16 and enc.params.numel() == 0
    d = torch.nn.functional.normalize(torch.randn(20, 3), dim=-1)
    x = ((d + 1) / 2).requires_grad_()  # tiny-cuda-nn's convention: directions mapped to [0, 1]
    y = enc(x)
    assert torch.allclose(y, nerfkern.spherical_harmonics_encoding(d, 4), atol=1e-6)
    cot = torch.randn(20, 16)
    (gx,) = torch.autograd.grad(y, x, cot)
    dd = (x.detach() * 2 - 1).requires_grad_()
    (gd,) = torch.autograd.grad(nerfkern.spherical_harmonics_encoding(dd, 4), dd, cot)
    assert torch.allclose(gx, 2 * gd, rtol=1e-6, atol=1e-6)


def test_frequency_layout_is_tiny_cuda_nns():
    """tiny-cuda-nn: per input dim, sin(2^k pi x), cos(2^k pi x) for k = 0.. (frequency.h)."""
    enc = tcnn.Encoding(2, {"otype": "Frequency", "n_frequencies": 3}, dtype=torch.float64)
    x = torch.tensor([[0.1, -0.7], [0.35, 2.0]], dtype=torch.float64)
    y = enc(x)
    assert y.shape == (2, 12)
    for i in range(2):
        for d in range(2):
            for k in range(3):
                a = 2.0**k * math.pi * x[i, d].item()
                assert abs(y[i, d * 6 + 2 * k].item() - math.sin(a)) < 1e-14
                assert abs(y[i, d * 6 + 2 * k + 1].item() - math.cos(a)) < 1e-14
    xg = x.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda v: enc(v), (xg,), eps=1e-6, atol=1e-8)


def test_identity_and_composite():
    cfg = {"otype": "Composite", "nested": [
        {"n_dims_to_encode": 3, **HASH},
        {"n_dims_to_encode": 3, "otype": "SphericalHarmonics", "degree": 2},
        {"otype": "Identity", "scale": 2.0, "offset": -1.0},  # the remaining 2 dims
    ]}
    enc = tcnn.Encoding(8, cfg)
    assert enc.n_output_dims == 8 + 4 + 2 and enc.params.numel() == 4 * 1024 * 2
    x = _x(30, 8, seed=1)
    y = enc(x)
    assert torch.equal(y[:, :8], nerfkern.hash_grid_encoding(x[:, :3].contiguous(), enc.params.view(4, 1024, 2), 4,
                                                             2.0))
    assert torch.allclose(y[:, 8:12], nerfkern.spherical_harmonics_encoding(x[:, 3:6] * 2 - 1, 2))
    assert torch.equal(y[:, 12:], x[:, 6:] * 2.0 - 1.0)
    zero = tcnn.Encoding(3, {"otype": "Composite", "nested": [{"n_dims_to_encode": 3, "otype": "Identity"},
                                                               {"otype": "Frequency", "n_frequencies": 2}]})
    assert zero.n_output_dims == 3  # the unspecified nested encoding gets 0 dims and is skipped


def test_composite_of_two_grids_splits_params_in_order():
    cfg = {"otype": "Composite", "nested": [{"n_dims_to_encode": 3, **HASH},
                                            {"n_dims_to_encode": 3, **HASH, "n_levels": 2}]}
    enc = tcnn.Encoding(6, cfg)
    assert enc.params.numel() == (4 + 2) * 1024 * 2
    x = _x(10, 6, seed=2)
    first = enc.params[: 4 * 1024 * 2].view(4, 1024, 2)
    second = enc.params[4 * 1024 * 2:].view(2, 1024, 2)
    want = torch.cat([nerfkern.hash_grid_encoding(x[:, :3].contiguous(), first, 4, 2.0),
                      nerfkern.hash_grid_encoding(x[:, 3:].contiguous(), second, 4, 2.0)], 1)
    assert torch.equal(enc(x), want)
    enc(x).sum().backward()
    assert enc.params.grad[: 8192].abs().sum() > 0 and enc.params.grad[8192:].abs().sum() > 0


# ----------------------------------------------------------------------------- networks


def test_network_is_bias_free_mlp_over_params():
    net = tcnn.Network(5, 3, MLP)
    assert net.params.numel() == 16 * 5 + 16 * 16 + 3 * 16
    x = _x(40, 5, seed=3)
    w0 = net.params[:80].view(16, 5)
    w1 = net.params[80:336].view(16, 16)
    w2 = net.params[336:].view(3, 16)
    want = torch.relu(torch.relu(x @ w0.T) @ w1.T) @ w2.T
    assert torch.allclose(net(x), want, atol=1e-6)
    bound = math.sqrt(6 / (16 + 5))
    assert w0.abs().max() <= bound and w0.abs().max() > 0.8 * bound  # Xavier uniform
    net(x).square().sum().backward()
    assert net.params.grad.shape == net.params.shape and bool((net.params.grad != 0).any())


@pytest.mark.parametrize("name, fn", [
    ("None", lambda v: v), ("ReLU", torch.relu), ("LeakyReLU", lambda v: torch.where(v > 0, v, 0.01 * v)),
    ("SiLU", lambda v: v * torch.sigmoid(v)), ("Exponential", torch.exp), ("Sine", torch.sin),
    ("Sigmoid", torch.sigmoid), ("Tanh", torch.tanh),
    ("Squareplus", lambda v: 0.5 * (10 * v + torch.sqrt((10 * v) ** 2 + 4)) / 10),
    ("Softplus", lambda v: torch.log(torch.exp(10 * v) + 1) / 10)])
def test_activations(name, fn):
    net = tcnn.Network(4, 4, {"otype": "CutlassMLP", "n_neurons": 8, "n_hidden_layers": 1, "activation": "ReLU",
                              "output_activation": name})
    x = _x(16, 4, seed=4)
    pre = torch.relu(x @ net.params[:32].view(8, 4).T) @ net.params[32:].view(4, 8).T
    assert torch.allclose(net(x), fn(pre), rtol=1e-5, atol=1e-6)


def test_network_with_input_encoding_stores_network_then_encoding():
    nwe = tcnn.NetworkWithInputEncoding(3, 2, HASH, MLP, seed=7)
    n_net = 16 * 8 + 16 * 16 + 2 * 16
    assert nwe.params.numel() == n_net + 4 * 1024 * 2
    assert nwe.params[n_net:].abs().max() <= 1e-4  # the encoding's table comes second
    x = _x(25, seed=5)
    enc = tcnn.Encoding(3, HASH)
    net = tcnn.Network(8, 2, MLP)
    with torch.no_grad():
        enc.params.copy_(nwe.params[n_net:])
        net.params.copy_(nwe.params[:n_net])
    assert torch.allclose(nwe(x), net(enc(x)), atol=1e-7)
    nwe(x).sum().backward()
    assert nwe.params.grad[:n_net].abs().sum() > 0 and nwe.params.grad[n_net:].abs().sum() > 0


def test_seed_makes_params_reproducible():
    a, b, c = tcnn.NetworkWithInputEncoding(3, 2, HASH, MLP), tcnn.NetworkWithInputEncoding(3, 2, HASH, MLP), \
        tcnn.NetworkWithInputEncoding(3, 2, HASH, MLP, seed=1)
    assert torch.equal(a.params, b.params) and not torch.equal(a.params, c.params)


def test_inputs_are_cast_and_checked():
    enc = tcnn.Encoding(3, HASH)
    x = _x(6).double()
    assert enc(x).dtype == torch.float32 and torch.equal(enc(x), enc(x.float()))
    with pytest.raises(ValueError, match="x must have shape \\[batch, 3\\]"):
        enc(torch.rand(6, 2))
    with pytest.raises(ValueError, match="x must have shape \\[batch, 3\\]"):
        enc(torch.rand(2, 6, 3))
    with pytest.warns(UserWarning, match="no fp16"):
        half = tcnn.Encoding(3, HASH, dtype=torch.float16)
    assert half.params.dtype == torch.float32
    assert tcnn.Encoding(3, HASH, dtype=torch.float64)(x).dtype == torch.float64


def test_config_errors_name_the_key():
    bad = [
        ((3, {"n_levels": 4}), ValueError, "needs an 'otype'"),
        ((3, "HashGrid"), TypeError, "encoding_config must be a dict"),
        ((3, {"otype": "OneBlob"}), ValueError, "'OneBlob' is not supported"),
        ((2, HASH), ValueError, "HashGrid encodes 3 dims"),
        ((3, {**HASH, "log2_hashmap_size": 31}), ValueError, "log2_hashmap_size'\\] must be"),
        ((3, {**HASH, "per_level_scale": 0}), ValueError, "per_level_scale'\\] must be > 0"),
        ((3, {**HASH, "base_resolution": 0}), ValueError, "base_resolution'\\] must be >= 1"),
        ((3, {**HASH, "interpolation": "Smoothstep"}), ValueError, "interpolation'\\] = 'Smoothstep' is not supported"),
        ((3, {**HASH, "type": "Dense"}), ValueError, "type'\\] = 'Dense' is not supported"),
        ((3, {**HASH, "n_features": 8}), ValueError, "not both"),
        ((3, {"otype": "SphericalHarmonics", "degree": 5}), ValueError, "degree'\\] must be >= 1 and <= 4"),
        ((4, {"otype": "SphericalHarmonics"}), ValueError, "SphericalHarmonics encodes 3 dims"),
        ((3, {"otype": "Composite", "nested": []}), ValueError, "non-empty list 'nested'"),
        ((3, {"otype": "Composite", "nested": [{"otype": "Identity"}, {"otype": "Identity"}]}), ValueError,
         "at most one nested"),
        ((3, {"otype": "Composite", "nested": [{"otype": "Identity", "n_dims_to_encode": 4}]}), ValueError,
         "encode 4 dims, more than the 3"),
        ((3, {"otype": "Composite", "nested": [{"otype": "OneBlob", "n_dims_to_encode": 3}]}), ValueError,
         "encoding_config\\['nested'\\]\\[0\\]: encoding 'OneBlob'"),
    ]
    for args, exc, match in bad:
        with pytest.raises(exc, match=match):
            tcnn.Encoding(*args)
    with pytest.raises(ValueError, match="'ReLu6' is not a tiny-cuda-nn activation"):
        tcnn.Network(3, 2, {**MLP, "activation": "ReLu6"})
    with pytest.raises(ValueError, match="network 'ResNet' is not supported"):
        tcnn.Network(3, 2, {"otype": "ResNet"})
    with pytest.raises(ValueError, match="n_output_dims must be >= 1"):
        tcnn.Network(3, 0, MLP)


def test_helpers_and_install():
    assert tcnn.supports_jit_fusion() is False
    tcnn.free_temporary_memory()
    code = ("import nerfkern.tcnn as t; t.install()\n"
            "import tinycudann\n"
            "assert tinycudann is t and tinycudann.Encoding is t.Encoding\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr


# -------------------------------------------------------- code written for tinycudann


class _NerfstudioStyleField(torch.nn.Module):
    """nerfstudio's tcnn code paths (field_components/encodings.py HashEncoding and SHEncoding,
    field_components/mlp.py MLP and MLPWithHashEncoding, fields/nerfacto_field.py), the calls
    copied as written there, with ``tcnn`` the module under test."""

    def __init__(self, tcnn, num_levels=8, min_res=4, max_res=64, log2_hashmap_size=12, features_per_level=2):
        super().__init__()
        growth_factor = np.exp((np.log(max_res) - np.log(min_res)) / (num_levels - 1)) if num_levels > 1 else 1
        encoding_config = {"otype": "HashGrid", "n_levels": num_levels, "n_features_per_level": features_per_level,
                           "log2_hashmap_size": log2_hashmap_size, "base_resolution": min_res,
                           "per_level_scale": growth_factor}
        network_config = {"otype": "FullyFusedMLP", "activation": "ReLU", "output_activation": "None",
                          "n_neurons": 64, "n_hidden_layers": 1}
        self.mlp_base = tcnn.NetworkWithInputEncoding(n_input_dims=3, n_output_dims=1 + 15,
                                                      encoding_config=encoding_config, network_config=network_config)
        self.direction_encoding = tcnn.Encoding(n_input_dims=3, encoding_config={"otype": "SphericalHarmonics",
                                                                                 "degree": 4})
        self.mlp_head = tcnn.Network(n_input_dims=self.direction_encoding.n_output_dims + 15, n_output_dims=3,
                                     network_config={"otype": "FullyFusedMLP", "activation": "ReLU",
                                                     "output_activation": "Sigmoid", "n_neurons": 64,
                                                     "n_hidden_layers": 2})
        self.position_encoding = tcnn.Encoding(n_input_dims=3, encoding_config={"otype": "Frequency",
                                                                                "n_frequencies": 2})

    def forward(self, positions, directions):
        positions_flat = positions.view(-1, 3)
        h = self.mlp_base(positions_flat).view(*positions.shape[:-1], -1)
        density_before_activation, base_mlp_out = torch.split(h, [1, 15], dim=-1)
        density = torch.exp(density_before_activation.to(positions))
        d = self.direction_encoding(((directions + 1.0) / 2.0).view(-1, 3))
        rgb = self.mlp_head(torch.cat([d, base_mlp_out.view(-1, 15)], dim=-1)).view(*positions.shape[:-1], -1)
        return rgb.to(directions), density, self.position_encoding(positions_flat)


def test_nerfstudio_style_field_trains_on_the_cpu():
    torch.manual_seed(0)
    field = _NerfstudioStyleField(tcnn)
    assert [n for n, _ in field.named_parameters()] == ["mlp_base.params", "direction_encoding.params",
                                                        "mlp_head.params", "position_encoding.params"]
    positions = torch.rand(4, 32, 3)
    directions = torch.nn.functional.normalize(torch.randn(4, 1, 3), dim=-1).expand(4, 32, 3)
    target = torch.rand(4, 32, 3)
    opt = torch.optim.Adam(field.parameters(), lr=1e-2, eps=1e-15)
    losses = []
    for _ in range(40):
        rgb, density, pe = field(positions, directions)
        assert rgb.shape == (4, 32, 3) and density.shape == (4, 32, 1) and pe.shape == (128, 12)
        loss = (rgb - target).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0]
    sd = field.state_dict()
    again = _NerfstudioStyleField(tcnn)
    again.load_state_dict(sd)
    out = again(positions, directions)
    assert torch.equal(out[0], field(positions, directions)[0])


def test_compile_fullgraph_through_network_with_input_encoding():
    nwe = tcnn.NetworkWithInputEncoding(3, 2, HASH, MLP)
    x = _x(64, seed=6)

    def f(x):
        return nwe(x).square().sum()

    torch._dynamo.reset()
    got = torch.compile(f, fullgraph=True)(x)
    (g_got,) = torch.autograd.grad(got, nwe.params)
    want = f(x)
    (g_want,) = torch.autograd.grad(want, nwe.params)
    assert torch.allclose(got, want, rtol=1e-5) and torch.allclose(g_got, g_want, rtol=1e-4, atol=1e-7)
