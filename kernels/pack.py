"""Layout kernels: ``packed_info`` from sorted per-sample ``ray_indices``."""

import warp as wp


@wp.kernel(enable_backward=False)
def pack_info_kernel(
    ray_offset: int,
    ray_indices: wp.array(dtype=wp.int64),
    # outputs
    packed_info: wp.array2d(dtype=wp.int64),
):
    """Ray ``r``'s segment of sorted ``ray_indices`` by two binary searches (no atomics)."""
    ray = wp.tid() + ray_offset
    n = ray_indices.shape[0]
    target = wp.int64(ray)
    # lower_bound(target)
    lo = int(0)
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if ray_indices[mid] < target:
            lo = mid + 1
        else:
            hi = mid
    first = lo
    # lower_bound(target + 1), searching from first
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if ray_indices[mid] <= target:
            lo = mid + 1
        else:
            hi = mid
    packed_info[ray, 0] = wp.int64(first)
    packed_info[ray, 1] = wp.int64(lo - first)
