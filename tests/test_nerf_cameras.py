"""Tests for nerfkern.nerf.cameras (ray generation and camera conventions)."""

import doctest
import math

import numpy as np
import pytest
import torch

from nerfkern.nerf import cameras, data, metrics, scene, viz
from nerfkern.nerf.cameras import (
    BLENDER_FAR,
    BLENDER_NEAR,
    focal_from_fov,
    fov_from_focal,
    get_rays,
    look_at,
    near_far_from_poses,
    normalize_directions,
    opencv_to_opengl,
    opengl_to_opencv,
    world_to_pixel,
)


def _random_pose(rng, n=None):
    """Random proper rotation + translation as [4, 4] (or [n, 4, 4]) float64."""
    shape = () if n is None else (n,)
    q, _ = np.linalg.qr(rng.standard_normal(shape + (3, 3)))
    q = q * np.sign(np.linalg.det(q))[..., None, None]  # det +1
    pose = np.zeros(shape + (4, 4))
    pose[..., :3, :3] = q
    pose[..., :3, 3] = rng.standard_normal(shape + (3,))
    pose[..., 3, 3] = 1.0
    return pose


def test_doctests_of_nerf_modules():
    for mod in (cameras, data, metrics, scene, viz):
        result = doctest.testmod(mod, raise_on_error=False, verbose=False)
        assert result.failed == 0, mod.__name__


def test_pixel_centres_and_axes_identity_pose():
    h, w, f = 3, 5, 2.0  # non-square to catch a transposed grid
    o, d = get_rays(h, w, f, torch.eye(4))
    assert o.shape == (h * w, 3) and d.shape == (h * w, 3)
    assert o.dtype == torch.float32
    assert torch.all(o == 0)
    for j in range(h):
        for i in range(w):
            k = j * w + i
            expected = [(i + 0.5 - w / 2) / f, -(j + 0.5 - h / 2) / f, -1.0]
            assert d[k].tolist() == pytest.approx(expected, abs=1e-7)
    # Top-left ray points left (-x) and up (+y); bottom-right right and down.
    assert d[0, 0] < 0 and d[0, 1] > 0
    assert d[-1, 0] > 0 and d[-1, 1] < 0


def test_world_rotation_and_translation():
    rng = np.random.default_rng(0)
    pose = _random_pose(rng)
    o, d = get_rays(4, 6, 3.0, torch.from_numpy(pose))
    assert o.dtype == torch.float64
    _, d_cam = get_rays(4, 6, 3.0, torch.eye(4, dtype=torch.float64))
    torch.testing.assert_close(d, d_cam @ torch.from_numpy(pose[:3, :3]).T)
    torch.testing.assert_close(o, torch.from_numpy(pose[:3, 3]).expand(24, 3))
    # Camera-space z of every direction is exactly -1: (R^T d)_z == -1.
    z = (d @ torch.from_numpy(pose[:3, :3]))[:, 2]
    torch.testing.assert_close(z, torch.full_like(z, -1.0))


def test_t_is_z_depth_and_projection_round_trip():
    c2w = torch.from_numpy(look_at([1.0, -3.0, 2.0], [0.1, 0.2, -0.3]))
    h, w, f = 7, 9, 8.5
    o, d = get_rays(h, w, f, c2w)
    for t in (0.5, 3.0):
        pts = o + t * d
        uv, z = world_to_pixel(pts, c2w, h, w, f)
        torch.testing.assert_close(z, torch.full_like(z, t))
        j, i = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        expected = torch.stack([i.reshape(-1) + 0.5, j.reshape(-1) + 0.5], dim=-1).double()
        torch.testing.assert_close(uv, expected)


def test_normalized_directions():
    c2w = torch.from_numpy(_random_pose(np.random.default_rng(1)))
    _, d = get_rays(5, 4, 3.0, c2w)
    _, du = get_rays(5, 4, 3.0, c2w, normalize=True)
    torch.testing.assert_close(torch.linalg.vector_norm(du, dim=-1), torch.ones(20, dtype=torch.float64))
    unit, norm = normalize_directions(d)
    torch.testing.assert_close(unit, du)
    torch.testing.assert_close(unit * norm, d)
    # Euclidean distance of o + t_z * d is t_z * ||d||; norm >= 1 (z component is -1).
    assert torch.all(norm >= 1.0)


def test_batch_matches_single_and_3x4():
    rng = np.random.default_rng(2)
    poses = torch.from_numpy(_random_pose(rng, 3)).float()
    o, d = get_rays(4, 5, 2.5, poses)
    assert o.shape == (3, 20, 3) and d.shape == (3, 20, 3)
    o34, d34 = get_rays(4, 5, 2.5, poses[:, :3, :])
    torch.testing.assert_close(o34, o)
    torch.testing.assert_close(d34, d)
    for n in range(3):
        on, dn = get_rays(4, 5, 2.5, poses[n])
        torch.testing.assert_close(o[n], on)
        torch.testing.assert_close(d[n], dn)


def test_dtype_rules_and_numpy_input():
    pose = np.eye(4)  # float64 numpy -> float32 (non-tensor input)
    o, d = get_rays(2, 2, 1.0, pose)
    assert d.dtype == torch.float32
    o, d = get_rays(2, 2, 1.0, pose.tolist(), dtype=torch.float64)
    assert d.dtype == torch.float64
    o, d = get_rays(2, 2, 1.0, torch.eye(4, dtype=torch.int64))
    assert d.dtype == torch.float32


def test_principal_point_and_focal_pair():
    _, d = get_rays(2, 4, (2.0, 4.0), torch.eye(4), cx=0.5, cy=1.5)
    # pixel (0, 0) centre (0.5, 0.5): x = 0, y = -(0.5 - 1.5) / 4 = 0.25
    assert d[0].tolist() == pytest.approx([0.0, 0.25, -1.0])
    # pixel (3, 1) centre (3.5, 1.5): x = 3 / 2, y = 0
    assert d[1 * 4 + 3].tolist() == pytest.approx([1.5, 0.0, -1.0])


@pytest.mark.parametrize(
    "kwargs, exc, word",
    [
        (dict(height=0), ValueError, "height"),
        (dict(width=-1), ValueError, "width"),
        (dict(height=2.5), TypeError, "height"),
        (dict(height=True), TypeError, "height"),
        (dict(focal=-1.0), ValueError, "focal"),
        (dict(focal=float("nan")), ValueError, "focal"),
        (dict(focal=(1.0, 2.0, 3.0)), ValueError, "focal"),
        (dict(c2w=torch.eye(3)), ValueError, "c2w"),
        (dict(c2w=torch.zeros(4)), ValueError, "c2w"),
        (dict(c2w=torch.zeros(2, 2, 4, 4)), ValueError, "c2w"),
        (dict(c2w=torch.zeros(4, 3)), ValueError, "c2w"),
        (dict(c2w=np.array([["a"] * 4] * 4)), TypeError, "c2w"),
        (dict(cx=float("inf")), ValueError, "cx"),
        (dict(normalize=1), TypeError, "normalize"),
        (dict(dtype=torch.int32), TypeError, "dtype"),
    ],
)
def test_get_rays_errors(kwargs, exc, word):
    args = dict(height=2, width=3, focal=1.0, c2w=torch.eye(4))
    args.update(kwargs)
    with pytest.raises(exc, match=word):
        get_rays(**args)


def test_focal_from_fov():
    assert focal_from_fov(800, 0.6911112070083618) == pytest.approx(1111.1110311937682)
    assert focal_from_fov(2, math.pi / 2) == pytest.approx(1.0)
    assert fov_from_focal(100, focal_from_fov(100, 0.7)) == pytest.approx(0.7)
    with pytest.raises(ValueError, match="camera_angle_x"):
        focal_from_fov(100, math.pi)
    with pytest.raises(ValueError, match="camera_angle_x"):
        focal_from_fov(100, 0.0)
    with pytest.raises(ValueError, match="width"):
        focal_from_fov(0, 0.5)
    with pytest.raises(TypeError, match="width"):
        focal_from_fov("800", 0.5)


def test_opencv_opengl_round_trip():
    rng = np.random.default_rng(3)
    poses = _random_pose(rng, 4)
    for p in (poses, torch.from_numpy(poses), poses[:, :3, :], poses[0]):
        back = opengl_to_opencv(opencv_to_opengl(p))
        assert type(back) is type(p)
        np.testing.assert_array_equal(np.asarray(back), np.asarray(p))
        conv = opencv_to_opengl(p)
        assert not np.allclose(np.asarray(conv), np.asarray(p))
    # Input is not modified in place.
    p = poses.copy()
    opencv_to_opengl(p)
    np.testing.assert_array_equal(p, poses)
    # Camera centre unchanged; columns 1 and 2 negated.
    gl = opencv_to_opengl(poses)
    np.testing.assert_array_equal(gl[:, :3, 3], poses[:, :3, 3])
    np.testing.assert_array_equal(gl[:, :3, 0], poses[:, :3, 0])
    np.testing.assert_array_equal(gl[:, :3, 1:3], -poses[:, :3, 1:3])


def _opencv_project(point, c2w_cv, f, cx, cy):
    """Textbook OpenCV pinhole: x_cam = R^T (X - C), u = f x/z + cx, v = f y/z + cy."""
    x = c2w_cv[:3, :3].T @ (np.asarray(point) - c2w_cv[:3, 3])
    return np.array([f * x[0] / x[2] + cx, f * x[1] / x[2] + cy]), x[2]


def test_known_camera_both_conventions():
    h, w, f = 40, 60, 50.0
    cx, cy = w / 2, h / 2
    # OpenCV camera at (0, 0, -4) with identity rotation: looks along world +z, y down.
    c2w_cv = np.eye(4)
    c2w_cv[:3, 3] = [0.0, 0.0, -4.0]
    c2w_gl = opencv_to_opengl(c2w_cv)
    # The world origin lies on the optical axis: image centre in both conventions.
    uv_cv, z_cv = _opencv_project([0.0, 0.0, 0.0], c2w_cv, f, cx, cy)
    uv_gl, z_gl = world_to_pixel(torch.zeros(3), c2w_gl, h, w, f)
    np.testing.assert_allclose(uv_cv, [cx, cy])
    np.testing.assert_allclose(uv_gl.numpy(), [cx, cy])
    assert z_cv == pytest.approx(4.0) and float(z_gl) == pytest.approx(4.0)
    # An off-axis point lands on the same pixel in both conventions.
    point = [0.5, 0.3, 1.0]
    uv_cv, _ = _opencv_project(point, c2w_cv, f, cx, cy)
    uv_gl, z_gl = world_to_pixel(torch.tensor(point, dtype=torch.float64), torch.from_numpy(c2w_gl), h, w, f)
    np.testing.assert_allclose(uv_gl.numpy(), uv_cv)
    # World +y is image-down for this camera (OpenCV y down): v > cy.
    assert uv_cv[1] > cy and uv_cv[0] > cx
    # With an even-sized image the image centre is a pixel corner; shifting the principal
    # point by half a pixel puts it at the centre of pixel (w/2, h/2), whose OpenGL ray
    # must then pass through the world origin at t = z-depth = 4.
    o, d = get_rays(h, w, f, torch.from_numpy(c2w_gl), cx=cx + 0.5, cy=cy + 0.5)
    k = (h // 2) * w + (w // 2)
    p = o[k] + 4.0 * d[k]
    torch.testing.assert_close(p, torch.zeros(3, dtype=torch.float64), atol=1e-12, rtol=0)


def test_look_at():
    eye, target = np.array([2.0, -1.0, 3.0]), np.array([0.2, 0.1, -0.1])
    c2w = look_at(eye, target)
    rot = c2w[:3, :3]
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    np.testing.assert_allclose(c2w[:3, 3], eye)
    uv, z = world_to_pixel(target, c2w, 10, 10, 8.0)
    np.testing.assert_allclose(uv.numpy(), [5.0, 5.0], atol=1e-5)
    assert float(z) == pytest.approx(np.linalg.norm(eye - target), rel=1e-6)
    # World up projects upwards in the image (smaller v).
    uv_up, _ = world_to_pixel(target + np.array([0.0, 0.0, 0.3]), c2w, 10, 10, 8.0)
    assert float(uv_up[1]) < 5.0 and abs(float(uv_up[0]) - 5.0) < 1e-4
    with pytest.raises(ValueError, match="up"):
        look_at([0.0, 0.0, 4.0])
    with pytest.raises(ValueError, match="eye"):
        look_at([1.0, 2.0])
    with pytest.raises(ValueError, match="differ"):
        look_at([0.0, 0.0, 0.0])


def test_near_far_from_poses_bounds_sampled_points():
    rng = np.random.default_rng(4)
    dirs = rng.standard_normal((20, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    poses = np.stack([look_at(4.0 * v) for v in dirs])
    near, far = near_far_from_poses(poses, 1.2)
    assert near == pytest.approx(2.8) and far == pytest.approx(5.2)
    h = w = 32
    f = focal_from_fov(w, 0.69)
    near_z, far_z = near_far_from_poses(poses, 1.2, height=h, width=w, focal=f)
    assert near_z < near and far_z == far
    # Every point of the ball that is inside the view frustum has a z-depth in bounds.
    pts = rng.standard_normal((4000, 3))
    pts *= 1.2 * rng.random((4000, 1)) ** (1 / 3) / np.linalg.norm(pts, axis=1, keepdims=True)
    for c2w in poses:
        uv, z = world_to_pixel(pts, c2w, h, w, f)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w) & (uv[:, 1] >= 0) & (uv[:, 1] <= h)
        assert torch.all(z[inside] >= near_z) and torch.all(z[inside] <= far_z)
    assert (BLENDER_NEAR, BLENDER_FAR) == (2.0, 6.0)
    with pytest.raises(ValueError, match="together"):
        near_far_from_poses(poses, 1.0, height=10)
    with pytest.raises(ValueError, match="scene_radius"):
        near_far_from_poses(poses, -1.0)
    with pytest.raises(ValueError, match="poses"):
        near_far_from_poses(np.zeros((3, 3)), 1.0)
