"""The standard 3DGS ``.ply`` (the original implementation's, which common viewers open):
binary little endian, one vertex per Gaussian with float properties ``x y z nx ny nz
f_dc_0..2 f_rest_0..(3(K-1)-1) opacity scale_0..2 rot_0..3`` - raw parameters (log scales,
logit opacity, unnormalised wxyz quaternion), ``f_rest`` channel-major (all of red's
coefficients, then green's, then blue's)."""

from __future__ import annotations

from pathlib import Path
from typing import Dict

import numpy as np
import torch

__all__ = ["export_ply", "read_ply"]


def _columns(n_rest: int):
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(n_rest)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def export_ply(model, path) -> Path:
    """Write ``model``'s Gaussians (a :class:`~nerfkern.nerf.splat.GaussianModel`) to ``path``."""
    p = {k: v.detach().to(torch.float32).cpu() for k, v in model.params.items()}
    n = p["means"].shape[0]
    rest = p["shN"].transpose(1, 2).reshape(n, -1)  # [N, 3, K-1] -> channel-major
    data = torch.cat([p["means"], torch.zeros(n, 3), p["sh0"].reshape(n, 3), rest, p["opacities"].reshape(n, 1),
                      p["scales"], p["quats"]], dim=1).numpy().astype("<f4")
    cols = _columns(rest.shape[1])
    header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {n}\n"
    header += "".join(f"property float {c}\n" for c in cols) + "end_header\n"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(np.ascontiguousarray(data).tobytes())
    return path


def read_ply(path) -> Dict[str, torch.Tensor]:
    """Read a 3DGS ``.ply`` (float properties, binary little endian) back into the model's
    parameter layout: ``means, scales, quats, opacities, sh0 [N, 1, 3], shN [N, K-1, 3]``."""
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    lines = raw[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError(f"{path}: only binary little-endian PLY is read")
    n = next(int(l.split()[2]) for l in lines if l.startswith("element vertex"))
    props = [l.split() for l in lines if l.startswith("property")]
    if any(pr[1] != "float" for pr in props):
        raise ValueError(f"{path}: only float properties are read")
    names = [pr[2] for pr in props]
    arr = np.frombuffer(raw, dtype="<f4", count=n * len(names), offset=end + len("end_header\n")).reshape(n, len(names))
    col = {c: i for i, c in enumerate(names)}
    take = lambda cs: torch.from_numpy(arr[:, [col[c] for c in cs]].copy())
    n_rest = sum(c.startswith("f_rest_") for c in names)
    return {"means": take(["x", "y", "z"]), "scales": take([f"scale_{i}" for i in range(3)]),
            "quats": take([f"rot_{i}" for i in range(4)]), "opacities": take(["opacity"])[:, 0],
            "sh0": take([f"f_dc_{i}" for i in range(3)])[:, None, :],
            "shN": take([f"f_rest_{i}" for i in range(n_rest)]).reshape(n, 3, n_rest // 3).transpose(1, 2).contiguous()}
