"""The hash grid against ``torch.compile`` and against two floors, per thread count, interleaved.

    python -m nerfkern.bench.hashgrid_floor [--points 16384] [--levels 12] [--log2-t 16]
                                            [--max-res 512] [--threads 1,2] [--rounds 5]
                                            [--no-compile]

Uniform random points, float32, ``F = 2``, base resolution 16, per-level scale
``exp(log(max_res / 16) / (L - 1))``. At every thread count of ``--threads`` it times, in
rounds that alternate all entries (min over the rounds, wall clock):

* ``warp``: :func:`nerfkern.hash_grid_encoding` forward (no grad), and forward+backward (the
  table gradient, with a fixed random cotangent; the points need no gradient);
* ``torch.compile`` of the twin, the same two;
* ``scalar kernels``: the same two on the kernels that address each feature of a row on its
  own (``F = 2`` runs the kernels that move rows as 2-vectors; the same results);
* the practical floor: ``index_select`` of the same ``8 N L`` rows from the table (in the
  kernels' level-major order: every row of a level before the next level), and for the
  backward the ``index_add_`` of as many ``F``-vectors into a zeroed gradient of the table's
  size, i.e. the gathers and scatters alone, without the cell arithmetic;
* the byte floor: ``bench_hashgrid.gather_bytes`` (64-byte lines) over the copy bandwidth
  measured at that thread count, and over ``--ref-bandwidth`` (GB/s; default 24, this
  project's 2-core machine when quiet), since a loaded machine's measured copy bandwidth
  drops with the load.

Prints the times and the ratios ``warp / torch.compile``, ``warp / practical floor``,
``warp / byte floor`` and ``warp / scalar kernels``, with the load average.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import torch

BASE = 16


def level_rows(x: torch.Tensor, n_levels: int, table_size: int, scale: float) -> torch.Tensor:
    """The ``8 N L`` flat rows (``l T + row``) the kernels gather, level-major (``[L, N, 8]``)."""
    from nerfkern.hashgrid import level_resolutions
    from nerfkern.reference.hashgrid import _PRIMES

    res_list = level_resolutions(n_levels, BASE, scale)
    res = torch.tensor(res_list, dtype=torch.float64)
    side = torch.tensor(res_list, dtype=torch.int64) + 1
    p = x.double().clamp(0, 1)[:, None, :] * res[None, :, None]
    i0 = torch.minimum(torch.floor(p), (res - 1)[None, :, None]).long()
    corners = torch.tensor([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)])
    v = i0[:, :, None, :] + corners
    dense = (side.clamp(max=4096) ** 3 <= table_size)[None, :, None]
    dense_row = (v * torch.stack([torch.ones_like(side), side, side * side], -1)[None, :, None, :]).sum(-1)
    h = v * torch.tensor(_PRIMES, dtype=torch.int64)
    hash_row = (h[..., 0] ^ h[..., 1] ^ h[..., 2]) & (table_size - 1)
    rows = torch.where(dense, dense_row, hash_row) + (torch.arange(n_levels) * table_size)[None, :, None]
    return rows.permute(1, 0, 2).reshape(-1).contiguous()


def entries(n: int, n_levels: int, log2_t: int, max_res: float, compile_: bool) -> dict:
    """Zero-arg callables by name (module docstring)."""
    import nerfkern
    import nerfkern.hashgrid as HG
    import nerfkern.reference as reference

    from .common import backward_of, compiled, no_grad

    table_size = 2**log2_t
    scale = math.exp(math.log(max_res / BASE) / (n_levels - 1))
    g = torch.Generator().manual_seed(0)
    table = ((torch.rand(n_levels, table_size, 2, generator=g) * 2 - 1) * 1e-4).requires_grad_()
    x = torch.rand(n, 3, generator=g)

    def op(x, table):
        return nerfkern.hash_grid_encoding(x, table, BASE, scale)

    def twin(x, table):
        return reference.hash_grid_encoding(x, table, BASE, scale)

    rows = level_rows(x, n_levels, table_size, scale)
    flat = table.detach().reshape(-1, 2)
    vals = torch.randn(rows.shape[0], 2, generator=g)
    grad = torch.zeros_like(flat)

    def gather():
        return flat.index_select(0, rows)

    def gather_scatter():
        flat.index_select(0, rows)
        grad.zero_()
        grad.index_add_(0, rows, vals)

    fns = {"warp forward": no_grad(op, x, table), "warp forward+backward": backward_of(op, (x, table)),
           "floor forward": gather, "floor forward+backward": gather_scatter}

    def scalar(f):
        def run():
            old = HG._PAIRS
            HG._PAIRS = False
            try:
                return f()
            finally:
                HG._PAIRS = old
        return run

    fns["scalar forward"] = scalar(no_grad(op, x, table))
    fns["scalar forward+backward"] = scalar(backward_of(op, (x, table)))
    if compile_:
        twin_c = compiled(twin)
        fns["torch.compile forward"] = no_grad(twin_c, x, table)
        fns["torch.compile forward+backward"] = backward_of(twin_c, (x, table))
    return fns


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerfkern.bench.hashgrid_floor", description=__doc__.split("\n\n")[0])
    p.add_argument("--points", type=int, default=16384)
    p.add_argument("--levels", type=int, default=12)
    p.add_argument("--log2-t", type=int, default=16)
    p.add_argument("--max-res", type=float, default=512)
    p.add_argument("--threads", default="1,2")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--no-compile", action="store_true", help="skip torch.compile of the twin")
    p.add_argument("--ref-bandwidth", type=float, default=24.0, help="GB/s of the second byte floor")
    args = p.parse_args(argv)
    threads = [int(t) for t in args.threads.split(",")]
    if args.points < 1 or args.levels < 2 or not 0 <= args.log2_t <= 24 or args.rounds < 1 or min(threads) < 1:
        p.error("--points >= 1, --levels >= 2, 0 <= --log2-t <= 24, --rounds >= 1, --threads >= 1")

    from .bench_hashgrid import gather_bytes
    from .measure import copy_bandwidth

    fns = entries(args.points, args.levels, args.log2_t, args.max_res, not args.no_compile)
    load0 = os.getloadavg()[0]
    best = {}
    bandwidth = {}
    for t in threads:
        torch.set_num_threads(t)
        bandwidth[t] = copy_bandwidth("cpu", 256 << 20, repeat=3)
        for f in fns.values():  # warm-up (compiles)
            f()
    for r in range(args.rounds):
        for t in (threads if r % 2 == 0 else threads[::-1]):
            torch.set_num_threads(t)
            for name, f in fns.items():
                t0 = time.perf_counter()
                f()
                ms = 1e3 * (time.perf_counter() - t0)
                best[t, name] = min(best.get((t, name), math.inf), ms)
    load1 = os.getloadavg()[0]
    size = f"{args.points} points, L={args.levels} F=2 T=2^{args.log2_t}, N_max={args.max_res:g}"
    print(f"hash grid {size}; load {load0:.2f} -> {load1:.2f}; min of {args.rounds} interleaved rounds, ms")
    for t in threads:
        print(f"{t} thread(s), copy bandwidth {bandwidth[t] / 1e9:.1f} GB/s:")
        for kind, backward in (("forward", False), ("forward+backward", True)):
            w = best[t, f"warp {kind}"]
            fl = best[t, f"floor {kind}"]
            n_bytes = gather_bytes(args.points, args.levels, 2**args.log2_t, backward=backward)
            byte_ms, ref_ms = 1e3 * n_bytes / bandwidth[t], n_bytes / args.ref_bandwidth / 1e6
            line = (f"  {kind:17s} warp {w:9.2f}  practical floor {fl:9.2f} ({w / fl:.2f}x)  "
                    f"byte floor {byte_ms:8.2f} ({w / byte_ms:.2f}x), at {args.ref_bandwidth:g} GB/s "
                    f"{ref_ms:7.2f} ({w / ref_ms:.2f}x)")
            sc = best[t, f"scalar {kind}"]
            line += f"  scalar kernels {sc:9.2f} ({w / sc:.2f}x)"
            c = best.get((t, f"torch.compile {kind}"))
            if c is not None:
                line += f"  torch.compile {c:9.2f} ({w / c:.2f}x)"
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
