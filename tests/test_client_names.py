"""Every name that nerfstudio 1.1.5 (which pins nerfacc 0.5.2) and nerfacc 0.5.3's examples take
from ``nerfacc`` and ``tinycudann``, imported the clients' way (``from M import N`` or
``import M`` then ``M.N``) in one fresh interpreter under ``nerfkern run``: each resolves to
nerfkern's front, and the nerfacc 0.5.2 -> 0.5.3 differences that touch a name behave as
0.5.3 (which the 0.5.2 clients' calls cannot tell apart; see ``DIFF``). The README's
"Running unmodified programs: nerfkern run" section has the same list as a table.

The list was made by reading the sources (``git grep -E 'nerfacc|tinycudann|tcnn\\.'`` over
nerfstudio v1.1.5's ``nerfstudio/`` and ``tests/``, and over nerfacc v0.5.3's ``examples/``),
not generated: a client's new import means a new row here.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

#: (module, name, how the client gets it, who uses it).
CLIENT_NAMES = [
    # nerfstudio 1.1.5
    ("nerfacc", "OccGridEstimator", "from", "nerfstudio model_components/ray_samplers.py; models/instant_ngp.py (nerfacc.OccGridEstimator)"),
    ("nerfacc", "accumulate_along_rays", "attr", "nerfstudio model_components/renderers.py"),
    ("nerfacc", "pack_info", "attr", "nerfstudio models/instant_ngp.py"),
    ("nerfacc", "render_weight_from_density", "attr", "nerfstudio models/instant_ngp.py"),
    ("nerfacc", "ray_aabb_intersect", "attr", "nerfstudio tests/utils/test_aabb_intersection.py"),
    ("tinycudann", "Encoding", "attr", "nerfstudio field_components/encodings.py (Frequency, HashGrid, SH); fields/sdf_field.py"),
    ("tinycudann", "Network", "attr", "nerfstudio field_components/mlp.py (MLP)"),
    ("tinycudann", "NetworkWithInputEncoding", "attr", "nerfstudio field_components/mlp.py (MLPWithHashEncoding)"),
    # nerfacc 0.5.3's examples
    ("nerfacc.estimators.occ_grid", "OccGridEstimator", "from", "examples train_ngp_nerf_occ.py, train_mlp_nerf.py, utils.py"),
    ("nerfacc.estimators.prop_net", "PropNetEstimator", "from", "examples train_ngp_nerf_prop.py, utils.py"),
    ("nerfacc.estimators.prop_net", "get_proposal_requires_grad_fn", "from", "examples train_ngp_nerf_prop.py"),
    ("nerfacc.grid", "ray_aabb_intersect", "from", "examples utils.py (render_image_with_occgrid_test)"),
    ("nerfacc.grid", "traverse_grids", "from", "examples utils.py (render_image_with_occgrid_test)"),
    ("nerfacc.volrend", "accumulate_along_rays_", "from", "examples utils.py (render_image_with_occgrid_test)"),
    ("nerfacc.volrend", "render_weight_from_density", "from", "examples utils.py (render_image_with_occgrid_test)"),
    ("nerfacc.volrend", "rendering", "from", "examples utils.py (render_image_with_occgrid, _with_propnet)"),
    ("tinycudann", "Encoding", "attr", "examples radiance_fields/ngp.py (Composite of SphericalHarmonics)"),
    ("tinycudann", "Network", "attr", "examples radiance_fields/ngp.py (FullyFusedMLP head)"),
    ("tinycudann", "NetworkWithInputEncoding", "attr", "examples radiance_fields/ngp.py (HashGrid + FullyFusedMLP)"),
]

#: nerfacc 0.5.2 -> 0.5.3 differences (``git diff v0.5.2 v0.5.3 -- nerfacc/``) that touch a listed
#: name; nerfkern's front is 0.5.3's. The probe below checks each 0.5.3 behaviour.
DIFF = {
    "traverse_grids": "returns (intervals, samples, termination_planes), 0.5.2 a pair; new arguments "
                      "traverse_steps_limit, over_allocate, rays_mask, t_sorted, t_indices, hits (only 0.5.3's "
                      "examples call it)",
    "OccGridEstimator": "sampling() calls sigma_fn/alpha_fn only when there are samples (0.5.2 called them with "
                        "empty tensors); new mark_invisible_cells(); the occupancy threshold averages the cells "
                        "with occs >= 0 (the same as 0.5.2 unless mark_invisible_cells ran)",
    "rendering": "the callbacks are not called with zero samples (empty outputs instead)",
    "accumulate_along_rays_": "new in 0.5.3 (in-place accumulation into outputs)",
    "RaySamples": "new field is_valid (traverse_grids' samples; examples utils.py does not read it)",
}

_PROBE = textwrap.dedent(r"""
    import importlib, json, sys
    import torch

    rows = json.loads(sys.argv[1])
    out = []
    for module, name, how, _ in rows:
        if how == "from":
            namespace = {}
            exec(f"from {module} import {name}", namespace)
            obj = namespace[name]
        else:
            obj = getattr(importlib.import_module(module), name)
        home = getattr(obj, "__module__", "")
        out.append([module, name, home])

    # the 0.5.3 behaviours behind the version differences
    from nerfacc.grid import traverse_grids
    from nerfacc.estimators.occ_grid import OccGridEstimator
    from nerfacc.volrend import accumulate_along_rays_, rendering
    from nerfacc import RaySamples
    rays_o = torch.tensor([[0.5, 0.5, -1.0], [5.0, 5.0, -1.0]])
    rays_d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    est = OccGridEstimator(roi_aabb=[0.0, 0.0, 0.0, 1.0, 1.0, 1.0], resolution=4)
    result = traverse_grids(rays_o, rays_d, est.binaries, est.aabbs, step_size=0.1)
    calls = []
    def sigma_fn(t0, t1, ri):
        calls.append(len(t0))
        return torch.ones_like(t0)
    est.binaries.zero_()  # nothing occupied: no samples
    ri, t0, t1 = est.sampling(rays_o, rays_d, sigma_fn=sigma_fn, render_step_size=0.1)
    colors, _, _, _ = rendering(t0, t1, ri, n_rays=2, rgb_sigma_fn=lambda a, b, r: (1 / 0, None))
    acc = torch.zeros(2, 1)
    accumulate_along_rays_(torch.tensor([0.5, 0.25]), None, torch.tensor([0, 1]), acc)
    checks = {
        "traverse_grids_returns_3": len(result) == 3 and result[2].shape == (2,),
        "sampling_skips_empty_sigma_fn": calls == [] and len(t0) == 0,
        "rendering_skips_empty_callbacks": colors.shape == (2, 3),
        "mark_invisible_cells": callable(getattr(est, "mark_invisible_cells", None)),
        "accumulate_along_rays_": acc.flatten().tolist() == [0.5, 0.25],
        "is_valid": "is_valid" in RaySamples.__dataclass_fields__ and result[1].is_valid is not None,
    }
    print("@@" + json.dumps({"names": out, "checks": checks}))
""")


def test_every_client_name_resolves_through_nerfkern_run(tmp_path):
    script = tmp_path / "probe.py"
    script.write_text(_PROBE)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-m", "nerfkern", "run", "--", str(script), json.dumps(CLIENT_NAMES)],
                         capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    data = json.loads(out.stdout.split("@@", 1)[1])
    assert len(data["names"]) == len(CLIENT_NAMES)
    for module, name, home in data["names"]:
        assert home.startswith("nerfkern."), (module, name, home)  # defined by nerfkern, not a real nerfacc/tcnn
        front = "nerfkern.tcnn" if module == "tinycudann" else "nerfkern."
        assert home.startswith(front), (module, name, home)
    assert data["checks"] == {k: True for k in data["checks"]} and len(data["checks"]) == 6, data["checks"]


def test_diff_names_are_listed():
    listed = {name for _, name, _, _ in CLIENT_NAMES} | {"RaySamples"}
    assert set(DIFF) <= listed
