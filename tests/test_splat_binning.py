"""The tile binning of :mod:`nerfkern.splat_projection` (``isect_tiles`` sorted,
``isect_offset_encode``): bitwise against the twin's stable sort of the 64-bit ids, with
adversarial depth ties (equal, signed zeros, negative, NaN, infinite), several cameras, the
packed layout, boxes outside the image, empty inputs and every split of the sorted Gaussians
over threads; the offset scan's sortedness flag at every position. (Validation and the unsorted layout: tests/test_splat_raster.py.)
"""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import nerfkern
import nerfkern._launch as _launch
import nerfkern.reference as reference

F64 = torch.float64


#: depth values that make the stable sort's ties and its unsigned bit order matter
_TIE_DEPTHS = (1.0, 1.0, 2.0, 0.5, 0.0, -0.0, -1.0, -3.0, float("nan"), float("inf"), float("-inf"), 3e38,
               1e-40, 7.25)


def _binning_scene(g, lead, n_tiles_x, n_tiles_y, tile_size, ties, dtype=torch.float32):
    shape = tuple(lead)
    w, h = n_tiles_x * tile_size, n_tiles_y * tile_size
    means2d = torch.rand(shape + (2,), generator=g, dtype=dtype) * torch.tensor([1.6 * w, 1.6 * h], dtype=dtype) \
        - torch.tensor([0.3 * w, 0.3 * h], dtype=dtype)  # some boxes wholly or partly outside
    radii = torch.randint(-1, 3 * tile_size, shape + (2,), generator=g, dtype=torch.int32)
    if ties:
        pick = torch.randint(0, len(_TIE_DEPTHS), shape, generator=g)
        depths = torch.tensor(_TIE_DEPTHS, dtype=dtype)[pick]
    else:
        depths = torch.rand(shape, generator=g, dtype=dtype) * 10
    return means2d, radii, depths


def _same_binning(args, kw, n_images, tw, th):
    got, want = nerfkern.isect_tiles(*args, **kw), reference.isect_tiles(*args, **kw)
    for a, b in zip(got, want):
        assert a.dtype == b.dtype and torch.equal(a, b)
    assert torch.equal(nerfkern.isect_offset_encode(got[1], n_images, tw, th),
                       reference.isect_offset_encode(want[1], n_images, tw, th))
    return got


@given(seed=st.integers(0, 2**16), n=st.integers(0, 40), cams=st.integers(1, 3), tw=st.integers(1, 5),
       th=st.integers(1, 5), ties=st.booleans(), packed=st.booleans(), threads=st.integers(1, 3),
       f64=st.booleans())
@settings(max_examples=40, deadline=None)
def test_isect_tiles_sorted_is_the_stable_key_sort(seed, n, cams, tw, th, ties, packed, threads, f64):
    """The counting-sort binning gives the stable key sort's ids, flatten ids and offsets bit for
    bit, for every split of the tile rows (thread counts 1-3, chunked however small)."""
    g = torch.Generator().manual_seed(seed)
    dtype = F64 if f64 else torch.float32
    old_threads, old_chunk = torch.get_num_threads(), _launch.MIN_SAMPLES_PER_CHUNK
    torch.set_num_threads(threads)
    _launch.MIN_SAMPLES_PER_CHUNK = 1
    try:
        if packed:
            means2d, radii, depths = _binning_scene(g, (n,), tw, th, 8, ties, dtype)
            image_ids = torch.randint(0, cams, (n,), generator=g)
            if n and seed % 2:
                image_ids, _ = image_ids.sort()  # gsplat's own packed order
            kw = dict(packed=True, n_images=cams, image_ids=image_ids, gaussian_ids=torch.randperm(n, generator=g))
        else:
            means2d, radii, depths = _binning_scene(g, (cams, n), tw, th, 8, ties, dtype)
            kw = {}
        _same_binning((means2d, radii, depths, 8, tw, th), kw, cams, tw, th)
    finally:
        torch.set_num_threads(old_threads)
        _launch.MIN_SAMPLES_PER_CHUNK = old_chunk


def test_isect_tiles_sorted_golden():
    """Hand-sorted lists: equal depths keep index order, -0.0 and negative depths sort after every
    positive one (unsigned bits), NaN after +inf."""
    means2d = torch.tensor([[[4.0, 4.0], [12.0, 4.0], [4.0, 4.0], [8.0, 8.0], [4.0, 4.0], [4.0, 4.0]]])
    radii = torch.tensor([[[2, 2], [2, 2], [2, 2], [5, 5], [2, 2], [2, 2]]], dtype=torch.int32)
    depths = torch.tensor([[1.0, 1.0, -0.0, 1.0, float("nan"), float("inf")]])
    tiles, ids, flat = nerfkern.isect_tiles(means2d, radii, depths, 8, 2, 1)
    assert tiles.tolist() == [[1, 1, 1, 2, 1, 1]]
    assert (ids >> 32).tolist() == [0, 0, 0, 0, 0, 1, 1]
    assert flat.tolist() == [0, 3, 5, 4, 2, 1, 3]
    assert nerfkern.isect_offset_encode(ids, 1, 2, 1).tolist() == [[[0, 5]]]


def test_isect_tiles_sorted_edges():
    """Empty inputs, nothing in view, one Gaussian over every tile of many images, and a larger
    random scene with many ties: each equal to the twin."""
    for lead in ((0,), (2, 0), (3, 1)):
        g = torch.Generator().manual_seed(1)
        means2d, radii, depths = _binning_scene(g, lead, 3, 2, 8, True)
        n_img = math.prod(lead[:-1])
        got = _same_binning((means2d, radii, depths, 8, 3, 2), {}, max(n_img, 1), 3, 2)
    culled = _same_binning((torch.full((2, 5, 2), -100.0), torch.full((2, 5, 2), 3, dtype=torch.int32),
                            torch.ones(2, 5), 8, 3, 2), {}, 2, 3, 2)
    assert culled[1].numel() == 0
    packed_empty = nerfkern.isect_tiles(torch.zeros(0, 2), torch.zeros(0, 2, dtype=torch.int32), torch.zeros(0), 8, 2,
                                        2, packed=True, n_images=3, image_ids=torch.zeros(0, dtype=torch.int64),
                                        gaussian_ids=torch.zeros(0, dtype=torch.int64))
    assert [t.numel() for t in packed_empty] == [0, 0, 0]
    big = _same_binning((torch.full((5, 1, 2), 20.0), torch.full((5, 1, 2), 40, dtype=torch.int32),
                         torch.arange(5.0).reshape(5, 1), 8, 5, 5), {}, 5, 5, 5)
    assert big[1].numel() == 125 and (big[1] & 0xFFFFFFFF).unique().numel() == 5
    g = torch.Generator().manual_seed(2)
    means2d, radii, depths = _binning_scene(g, (1, 3000), 8, 6, 16, True)
    old_chunk = _launch.MIN_SAMPLES_PER_CHUNK
    _launch.MIN_SAMPLES_PER_CHUNK = 1
    try:
        got = _same_binning((means2d, radii, depths, 16, 8, 6), {}, 1, 8, 6)
    finally:
        _launch.MIN_SAMPLES_PER_CHUNK = old_chunk
    assert got[1].numel() > 3000
    unsorted = nerfkern.isect_tiles(means2d, radii, depths, 16, 8, 6, sort=False)
    want = reference.isect_tiles(means2d, radii, depths, 16, 8, 6, sort=False)
    assert all(torch.equal(a, b) for a, b in zip(unsorted, want))


def test_isect_tiles_sorted_bad_image_ids_stay_in_bounds():
    """With value checks off, packed image ids outside [0, n_images) are dropped (zeros in their
    places) instead of written outside the outputs."""
    from nerfkern._checks import set_value_checks

    means2d = torch.tensor([[4.0, 4.0], [4.0, 4.0], [12.0, 4.0]])
    radii = torch.full((3, 2), 2, dtype=torch.int32)
    old = set_value_checks(False)
    try:
        tiles, ids, flat = nerfkern.isect_tiles(means2d, radii, torch.ones(3), 8, 2, 1, packed=True, n_images=1,
                                                image_ids=torch.tensor([0, 5, -2]), gaussian_ids=torch.arange(3))
    finally:
        set_value_checks(old)
    assert tiles.tolist() == [1, 1, 1] and ids.numel() == 3
    assert flat.tolist() == [0, 0, 0] and ids[1:].tolist() == [0, 0]


def test_isect_offset_encode_flags_every_unsorted_pair():
    """The CPU scan that finds the offsets flags an id below its predecessor at every position
    (inside a row of 8, at a row's start, across parts, in the ids after the last row), for
    1-3 parts; non-decreasing ids (ties included) pass and give the twin's offsets."""
    old = torch.get_num_threads()
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            for n in (1, 2, 7, 8, 9, 16, 17, 25, 41):
                k = torch.arange(n)
                ids = (k // 3 << 32) | (k % 3 // 2 * 7)  # ties: pairs of equal ids
                want = reference.isect_offset_encode(ids, 2, 4, 3)
                assert torch.equal(nerfkern.isect_offset_encode(ids, 2, 4, 3), want)
                for i in range(1, n):
                    bad = ids.clone()
                    bad[i] = bad[i - 1] - 1
                    with pytest.raises(ValueError, match="isect_ids must be sorted"):
                        nerfkern.isect_offset_encode(bad, 2, 4, 3)
    finally:
        torch.set_num_threads(old)


def test_isect_offset_encode_unsorted_without_value_checks():
    """With value checks off an unsorted list raises nothing and the offsets are the binary
    search's (the twin's searchsorted), read in bounds."""
    from nerfkern._checks import set_value_checks

    ids = torch.tensor([5, 1, 3, 0, 7, 2, 2, 6, 4, 1, 0], dtype=torch.int64) << 32
    old = set_value_checks(False)
    try:
        got = nerfkern.isect_offset_encode(ids, 1, 4, 2)
    finally:
        set_value_checks(old)
    assert torch.equal(got, reference.isect_offset_encode(ids, 1, 4, 2))


def test_isect_tiles_bin_skips_malformed_boxes():
    """The histogram and the scatter count and place only boxes inside the grid of images in
    range (one corner below 0, an end past the grid, an empty box, an order index outside the
    boxes, an image outside [0, n_images) are skipped), for 1-3 parts, in bounds."""
    from nerfkern import splat_projection as sp

    boxes = torch.tensor([[0, 0, 2, 1], [-1, 0, 1, 1], [0, -1, 1, 1], [1, 0, 4, 1], [0, 1, 1, 3], [2, 0, 2, 1],
                          [1, 1, 3, 2], [0, 0, 1, 1], [0, 0, 3, 2]], dtype=torch.int32)
    order = torch.tensor([0, 1, 2, 3, 4, 5, 6, 9, 8])  # 9: no such box
    depth = torch.arange(9, dtype=torch.int64) + 100
    image = torch.tensor([0, 0, 0, 0, 0, 0, 0, 0, 1])  # the last one outside n_images = 1
    keys = image << 32 | depth
    want_tiles = [0, 1, 4, 5]  # Gaussian 0 on tiles 0, 1; Gaussian 6 on tiles 4, 5
    for parts in (1, 2, 3):
        ids, flat = sp._isect_bin_op(order, keys, boxes.reshape(-1), 1, 3, 2, 3, 5, parts, 1)
        assert (ids[:4] >> 32).tolist() == want_tiles
        assert (ids[:4] & 0xFFFFFFFF).tolist() == [100, 100, 106, 106]
        assert flat.tolist() == [0, 0, 6, 6, 0] and ids[4].item() == 0
