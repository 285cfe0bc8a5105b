"""Point-cloud PLY files (nerfkern.nerf.pointcloud) and nerfstudio's ``ply_file_path``: ASCII and
binary files from an independent writer, the points in the poses' world under the dataset's
normalisation, bad files named; and the refusal of images of different sizes in one dataset."""

import json
import struct

import numpy as np
import pytest
from PIL import Image

from nerfkern.nerf.formats import load_nerfstudio
from nerfkern.nerf.pointcloud import read_points_ply

_H, _W = 12, 16
_PACK = {"float": "f", "double": "d", "uchar": "B", "int": "i", "short": "h"}


def _write_ply(path, columns, fmt="ascii", extra_after=0, before=None):
    """A PLY file written by hand: ``columns`` is [(type, name, values)] of the vertex element;
    ``extra_after`` faces (a list property) after it; ``before`` a scalar element before it."""
    n = len(columns[0][2])
    head = ["ply", f"format {fmt} 1.0", "comment written by the test"]
    if before is not None:
        head += [f"element camera {before}", "property float f"]
    head += [f"element vertex {n}"] + [f"property {t} {name}" for t, name, _ in columns]
    if extra_after:
        head += [f"element face {extra_after}", "property list uchar int vertex_indices"]
    head.append("end_header")
    out = ("\n".join(head) + "\n").encode("ascii")
    if fmt == "ascii":
        rows = [" 0.5" for _ in range(before or 0)]
        rows += [" ".join(repr(float(c[2][k])) if c[0] in ("float", "double") else str(int(c[2][k])) for c in columns)
                 for k in range(n)]
        rows += ["3 0 1 2" for _ in range(extra_after)]
        return path.write_bytes(out + ("\n".join(rows) + "\n").encode("ascii"))
    e = "<" if fmt == "binary_little_endian" else ">"
    body = b"".join(struct.pack(e + "f", 0.5) for _ in range(before or 0))
    for k in range(n):
        body += b"".join(struct.pack(e + _PACK[t], v[k]) for t, _, v in columns)
    body += b"".join(struct.pack(e + "Biii", 3, 0, 1, 2) for _ in range(extra_after))
    path.write_bytes(out + body)


def _cloud(n=7, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-2, 2, (n, 3)).astype(np.float32).astype(np.float64)
    rgb = rng.integers(0, 256, (n, 3))
    return xyz, rgb


def _cols(xyz, rgb=None, xyz_type="float", extra=True):
    cols = [(xyz_type, a, xyz[:, k]) for k, a in enumerate("xyz")]
    if extra:
        cols.append(("float", "nx", np.zeros(len(xyz))))
    if rgb is not None:
        cols += [("uchar", c, rgb[:, k]) for k, c in enumerate(("red", "green", "blue"))]
    return cols


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_read_points_ply_formats(tmp_path, fmt):
    xyz, rgb = _cloud()
    p = tmp_path / "p.ply"
    _write_ply(p, _cols(xyz, rgb, "double" if fmt == "binary_big_endian" else "float"), fmt, extra_after=2, before=1)
    got, col = read_points_ply(p)
    np.testing.assert_array_equal(got, xyz)
    assert col.dtype == np.uint8 and col.tolist() == rgb.tolist()
    _write_ply(p, _cols(xyz), fmt)  # no colours
    got, col = read_points_ply(p)
    np.testing.assert_array_equal(got, xyz)
    assert col is None
    # float colours are 0-1
    _write_ply(p, _cols(xyz, extra=False) + [("float", c, np.full(len(xyz), 0.5)) for c in ("red", "green", "blue")],
               fmt)
    assert read_points_ply(p)[1].tolist() == [[128, 128, 128]] * len(xyz)


def test_read_points_ply_bad_files_are_named(tmp_path):
    xyz, rgb = _cloud()
    p = tmp_path / "bad.ply"
    with pytest.raises(FileNotFoundError, match="bad.ply"):
        read_points_ply(p)
    p.write_bytes(b"not a ply")
    with pytest.raises(ValueError, match=r"bad\.ply: not a PLY file"):
        read_points_ply(p)
    _write_ply(p, [c for c in _cols(xyz, rgb) if c[1] != "z"])
    with pytest.raises(ValueError, match="no 'z' property"):
        read_points_ply(p)
    _write_ply(p, _cols(xyz, rgb), "binary_little_endian")
    p.write_bytes(p.read_bytes()[:-5])
    with pytest.raises(ValueError, match="declares 7 vertices, the file holds 6"):
        read_points_ply(p)
    p.write_bytes(p.read_bytes().replace(b"binary_little_endian", b"binary_middle_endian"))
    with pytest.raises(ValueError, match="header line 2.*unsupported format"):
        read_points_ply(p)
    bad = xyz.copy()
    bad[3, 1] = np.nan
    _write_ply(p, _cols(bad), "binary_little_endian")
    with pytest.raises(ValueError, match="vertex 3 has a non-finite coordinate"):
        read_points_ply(p)


def _capture(root, applied=True, sizes=None):
    (root / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for k in range(4):
        w, h = sizes[k] if sizes else (_W, _H)
        Image.fromarray(np.full((h, w, 3), 40 * k, np.uint8)).save(root / "images" / f"f{k}.png")
        pose = np.eye(4)
        pose[:3, 3] = [k - 1.5, 0.5 * k, 4.0]
        frames.append({"file_path": f"images/f{k}.png", "transform_matrix": pose.tolist()})
        if sizes:
            frames[-1].update(w=w, h=h)
    meta = {"fl_x": 14.0, "cx": _W / 2, "cy": _H / 2, "w": _W, "h": _H, "frames": frames}
    if applied:  # what the PLY already holds: never applied again
        meta["applied_transform"] = [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, -1, 0]]
    return meta


def test_nerfstudio_ply_file_path_is_the_sparse_points(tmp_path):
    meta = _capture(tmp_path)
    xyz, rgb = _cloud(50, seed=1)
    xyz[:, 2] -= 1.0  # in front of the cameras (they look down -z from z = 4)
    _write_ply(tmp_path / "sparse_pc.ply", _cols(xyz, rgb), "ascii")
    meta["ply_file_path"] = "sparse_pc.ply"
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    ds = load_nerfstudio(tmp_path, "all", normalize="none")
    np.testing.assert_allclose(ds.points.numpy(), xyz)  # the poses' world: applied_transform is not applied again
    assert ds.point_colors.tolist() == rgb.tolist()
    lo, hi = np.percentile(xyz, 1, axis=0), np.percentile(xyz, 99, axis=0)
    np.testing.assert_allclose(ds.aabb, np.concatenate([lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo)]))
    z = 4.0 - xyz[:, 2]  # the cameras look straight down -z: depth = 4 - z for each of them
    assert ds.near == pytest.approx(0.9 * np.percentile(z, 0.1), rel=1e-6)
    # under the normalisation the points move with the poses
    dn = load_nerfstudio(tmp_path, "all")
    t = np.array(dn.transform).reshape(3, 4)
    np.testing.assert_allclose(dn.points.numpy(), xyz @ t[:, :3].T + t[:, 3], atol=1e-12)
    # errors name the file and the key
    for change, exc, match in [
        (lambda m: m.update(ply_file_path="nope.ply"), FileNotFoundError, r"transforms\.json: 'ply_file_path' names"),
        (lambda m: m.update(ply_file_path=3), ValueError, "'ply_file_path' must be a non-empty string"),
    ]:
        bad = json.loads(json.dumps(meta))
        change(bad)
        (tmp_path / "transforms.json").write_text(json.dumps(bad))
        with pytest.raises(exc, match=match):
            load_nerfstudio(tmp_path, "all")


def test_images_of_different_sizes_are_refused_naming_both_entries(tmp_path):
    meta = _capture(tmp_path, applied=False, sizes=[(_W, _H), (_W, _H), (_W + 4, _H), (_W, _H)])
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"frames\[2\].*20x12.*differs from 16x12.*frames\[0\]"):
        load_nerfstudio(tmp_path, "all")
