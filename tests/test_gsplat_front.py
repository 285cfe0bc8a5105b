"""nerfkern.gsplat: gsplat 1.5.3's ``rasterization`` and its ops on nerfkern's kernels.

``test_rasterization`` ports gsplat's tests/test_rasterization.py::test_rasterization to the
CPU: the same parameter grid (per-view colours, SH degree None/3, render modes, packed, batch
dimensions) at CPU sizes, the same shape checks, and the comparison gsplat makes between its
fused ``rasterization`` and its torch-autograd ``_rasterization``: here the front on the Warp
ops against the same composition on the ops' pure-torch twins (:mod:`nerfkern.reference`),
which the op families' own tests check against gsplat's formulas and per-pixel loops.
"""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
import types

import pytest
import torch

import nerfkern.gsplat as gsplat
from nerfkern.gsplat import rendering

from nerfkern.testing import assert_close


def _scene(batch_dims=(), n=300, c=2, width=48, height=40, dtype=torch.float32, per_view_color=False,
           sh_degree=None, seed=42, channels=3):
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(batch_dims + (n, 3), generator=g, dtype=dtype) * 2 - 1
    means[..., 2] += 3.0  # in front of the cameras at the origin
    quats = torch.randn(batch_dims + (n, 4), generator=g, dtype=dtype)
    scales = torch.rand(batch_dims + (n, 3), generator=g, dtype=dtype) * 0.1 + 0.01
    opacities = torch.rand(batch_dims + (n,), generator=g, dtype=dtype)
    lead = batch_dims + ((c,) if per_view_color else ()) + (n,)
    colors = (torch.rand(lead + (channels,), generator=g, dtype=dtype) if sh_degree is None
              else torch.rand(lead + ((sh_degree + 1) ** 2, 3), generator=g, dtype=dtype))
    focal = 40.0
    Ks = torch.tensor([[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]], dtype=dtype)
    Ks = Ks.expand(batch_dims + (c, 3, 3)).contiguous()
    viewmats = torch.eye(4, dtype=dtype).repeat(batch_dims + (c, 1, 1))
    viewmats[..., 1:, 0, 3] = torch.linspace(-0.3, 0.3, max(c - 1, 1), dtype=dtype)[: c - 1]  # distinct cameras
    return dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors, viewmats=viewmats,
                Ks=Ks, width=width, height=height)


def _reference(**kw):
    return rendering.rasterize_with(rendering.reference_ops(), **kw)


@pytest.mark.parametrize("per_view_color", [True, False])
@pytest.mark.parametrize("sh_degree", [None, 3])
@pytest.mark.parametrize("render_mode", ["RGB", "RGB+D", "D"])
@pytest.mark.parametrize("packed", [True, False])
@pytest.mark.parametrize("batch_dims", [(), (2,), (1, 2)])
def test_rasterization(per_view_color, sh_degree, render_mode, packed, batch_dims):
    torch.manual_seed(42)
    c = 3
    scene = _scene(batch_dims, n=60, c=c, width=32, height=24, per_view_color=per_view_color, sh_degree=sh_degree)
    renders, alphas, meta = gsplat.rasterization(**scene, sh_degree=sh_degree, render_mode=render_mode, packed=packed)
    h, w = scene["height"], scene["width"]
    channels = {"D": 1, "RGB": 3, "RGB+D": 4}[render_mode]
    assert renders.shape == batch_dims + (c, h, w, channels)
    assert alphas.shape == batch_dims + (c, h, w, 1)
    _renders, _alphas, _meta = _reference(**scene, sh_degree=sh_degree, render_mode=render_mode, packed=False)
    torch.testing.assert_close(renders, _renders, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(alphas, _alphas, rtol=1e-4, atol=1e-4)
    assert alphas.max() > 0.5  # the scene is in view: the comparison compares something


def test_meta_keys_and_ids_follow_gsplat():
    scene = _scene(n=50)
    _, _, meta = gsplat.rasterization(**scene)
    assert {"camera_ids", "gaussian_ids", "radii", "means2d", "depths", "conics", "opacities", "tile_width",
            "tile_height", "tiles_per_gauss", "isect_ids", "flatten_ids", "isect_offsets", "width", "height",
            "tile_size", "n_batches", "n_cameras"} <= set(meta)
    assert meta["tile_width"] == math.ceil(scene["width"] / 16) and meta["tile_height"] == math.ceil(scene["height"] / 16)
    assert meta["isect_offsets"].shape == (2, meta["tile_height"], meta["tile_width"])
    nnz = meta["gaussian_ids"].shape[0]
    assert meta["means2d"].shape == (nnz, 2) and meta["radii"].shape == (nnz, 2) and (meta["radii"] > 0).all()
    _, _, dense = gsplat.rasterization(**scene, packed=False)
    visible = (dense["radii"] > 0).all(-1)
    assert int(visible.sum()) == nnz
    torch.testing.assert_close(dense["means2d"][meta["camera_ids"], meta["gaussian_ids"]], meta["means2d"])


@pytest.mark.parametrize("packed", [False, True])
@pytest.mark.parametrize("render_mode", ["RGB", "RGB+ED", "ED"])
@pytest.mark.parametrize("rasterize_mode", ["classic", "antialiased"])
def test_float64_equals_the_twin_composition(packed, render_mode, rasterize_mode):
    scene = _scene(n=80, dtype=torch.float64)
    bg = torch.rand(2, 3, dtype=torch.float64)
    kw = dict(render_mode=render_mode, rasterize_mode=rasterize_mode, backgrounds=bg)
    got = gsplat.rasterization(**scene, packed=packed, **kw)
    want = _reference(**scene, packed=packed, **kw)
    for name, a, b in zip(("render_colors", "render_alphas"), got[:2], want[:2]):
        assert_close(a, b, name=name)


def test_channel_chunks_and_covars_give_the_same_image():
    scene = _scene(n=60, dtype=torch.float64, channels=7)
    bg = torch.rand(2, 7, dtype=torch.float64)
    whole = gsplat.rasterization(**scene, backgrounds=bg)
    chunked = gsplat.rasterization(**scene, backgrounds=bg, channel_chunk=3, segmented=True)
    assert_close(chunked[0], whole[0], name="chunked colours")
    assert_close(chunked[1], whole[1], name="chunked alphas")
    covars, _ = gsplat.quat_scale_to_covar_preci(scene["quats"], scene["scales"], compute_preci=False)
    via_covars = gsplat.rasterization(**{**scene, "quats": None, "scales": None}, covars=covars, backgrounds=bg)
    assert_close(via_covars[0], whole[0], name="colours from covars")


def test_gradients_reach_every_input_and_match_the_twin_composition():
    scene = _scene(n=40, c=2, width=24, height=20, dtype=torch.float64, sh_degree=1)
    bg = torch.rand(2, 3, dtype=torch.float64)
    names = ["means", "quats", "scales", "opacities", "colors", "viewmats"]
    grads = {}
    for label, fn in (("warp", gsplat.rasterization), ("twin", _reference)):
        leaves = {k: scene[k].clone().requires_grad_(True) for k in names}
        b = bg.clone().requires_grad_(True)
        kwargs = {**scene, **leaves}
        if fn is _reference:
            kwargs["packed"] = True
        rgb, alpha, _ = fn(**kwargs, sh_degree=1, backgrounds=b, render_mode="RGB+D")
        w = torch.linspace(0.5, 1.5, rgb.numel(), dtype=torch.float64).reshape(rgb.shape)
        ((rgb * w).sum() + alpha.square().sum()).backward()
        grads[label] = {k: v.grad for k, v in leaves.items()} | {"backgrounds": b.grad}
    for k, g in grads["warp"].items():
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0, k
        torch.testing.assert_close(g, grads["twin"][k], rtol=1e-7, atol=1e-9, msg=k)


def test_gradcheck_through_the_front():
    scene = _scene(n=6, c=1, width=12, height=10, dtype=torch.float64)
    scene["scales"] = scene["scales"] + 0.1  # a few pixels wide at this focal length
    bg = torch.rand(1, 3, dtype=torch.float64)
    names = ["means", "quats", "scales", "opacities", "colors"]

    def f(means, quats, scales, opacities, colors, backgrounds):
        rgb, alpha, _ = gsplat.rasterization(**{**scene, "means": means, "quats": quats, "scales": scales,
                                                "opacities": opacities, "colors": colors}, backgrounds=backgrounds)
        return rgb, alpha

    inputs = tuple(scene[k].clone().requires_grad_(True) for k in names) + (bg.requires_grad_(True),)
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("option,value,message", [
    ("distributed", True, "distributed=True"),
    ("camera_model", "fisheye", "camera_model='fisheye'"),
    ("with_ut", True, "with_ut=True"),
    ("with_eval3d", True, "with_eval3d=True"),
    ("radial_coeffs", torch.zeros(2, 6), "radial_coeffs"),
    ("rolling_shutter", rendering.RollingShutterType.ROLLING_TOP_TO_BOTTOM, "rolling_shutter="),
    ("sparse_grad", True, "sparse_grad=True"),
])
def test_options_not_built_raise_not_implemented_naming_them(option, value, message):
    with pytest.raises(NotImplementedError, match=message.replace("(", r"\(")):
        gsplat.rasterization(**_scene(n=4), **{option: value})


@pytest.mark.parametrize("change,exc,message", [
    (dict(render_mode="RGBD"), ValueError, "render_mode must be one of"),
    (dict(rasterize_mode="fast"), ValueError, "rasterize_mode must be one of"),
    (dict(tile_size=0), ValueError, "tile_size must be >= 1"),
    (dict(channel_chunk=1.5), TypeError, "channel_chunk must be an int"),
    (dict(opacities=torch.rand(5)), ValueError, "opacities must have shape"),
    (dict(Ks=torch.eye(3)[None]), ValueError, "Ks must have shape"),
    (dict(viewmats=torch.eye(4)), ValueError, "viewmats must have shape"),
    (dict(colors=torch.rand(4, 9, 3)), ValueError, "colors must have shape"),
    (dict(sh_degree=2), ValueError, "colors must have shape"),
    (dict(backgrounds=torch.rand(3)), ValueError, "backgrounds must have shape"),
    (dict(means=[[0.0, 0.0, 1.0]]), TypeError, "means must be a torch.Tensor"),
])
def test_bad_input_is_a_named_error(change, exc, message):
    with pytest.raises(exc, match=message):
        gsplat.rasterization(**{**_scene(n=4), **change})


def test_not_built_names_raise_not_implemented():
    with pytest.raises(NotImplementedError, match="gsplat.DefaultStrategy is not available"):
        gsplat.DefaultStrategy
    with pytest.raises(AttributeError):
        gsplat.no_such_name
    for name in gsplat.__all__:
        assert getattr(gsplat, name) is not None


_CLIENT = textwrap.dedent("""
    import sys, torch
    import gsplat
    from gsplat.rendering import rasterization
    from gsplat import isect_tiles, rasterize_to_pixels
    means = torch.tensor([[0.0, 0.0, 2.0]]); quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    K = torch.tensor([[[50.0, 0.0, 16.0], [0.0, 50.0, 16.0], [0.0, 0.0, 1.0]]])
    rgb, alpha, meta = rasterization(means, quats, torch.full((1, 3), 0.1), torch.tensor([0.9]), torch.ones(1, 3),
                                     torch.eye(4)[None], K, 32, 32)
    print(gsplat.__file__, gsplat.__version__, tuple(rgb.shape), float(alpha.max()) > 0.5, sep="|")
""")


def test_install_registers_gsplat_and_refuses_a_foreign_one(monkeypatch):
    saved = {k: v for k, v in sys.modules.items() if k == "gsplat" or k.startswith("gsplat.")}
    try:
        gsplat.install()
        gsplat.install()  # again: harmless
        import gsplat as client
        from gsplat.rendering import rasterization
        assert client is gsplat and rasterization is gsplat.rasterization
        monkeypatch.setitem(sys.modules, "gsplat.strategy", types.ModuleType("gsplat.strategy"))
        with pytest.raises(RuntimeError, match="another gsplat is already imported"):
            gsplat.install()
    finally:
        for k in [k for k in sys.modules if k == "gsplat" or k.startswith("gsplat.")]:
            del sys.modules[k]
        sys.modules.update(saved)


def test_nerfkern_run_resolves_gsplat(tmp_path):
    script = tmp_path / "client.py"
    script.write_text(_CLIENT)
    out = subprocess.run([sys.executable, "-m", "nerfkern.run", "--gsplat", "--", str(script)], capture_output=True,
                         text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    file, version, shape, opaque = out.stdout.strip().split("|")
    assert file.endswith("nerfkern/gsplat/__init__.py") and version == "1.5.3", out.stdout
    assert shape == "(1, 32, 32, 3)" and opaque == "True", out.stdout
