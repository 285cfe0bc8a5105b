"""The launcher's choice of path (``nerfkern._launch.launch_plan``, pure) and ``launch``
following it; the CUDA half runs where a GPU is present (two GPUs for the device test).

What the CPU cannot run is covered by the plan: a CUDA input never takes the CPU machinery
(OpenMP team, chunking), runs on the input's own device, and asks for a device guard exactly
when that device is not torch's current one.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import subprocess
import sys

import pytest
import torch
import warp as wp
from hypothesis import given
from hypothesis import strategies as st

import nerfkern
from nerfkern import _launch
from nerfkern import _checks as V
from nerfkern import reference
from nerfkern._launch import LaunchPlan, cpu, cuda, launch_plan, warp_abi
from nerfkern.kernels import render as KR
from nerfkern.kernels import scan as K
from nerfkern.testing import ragged_batch

HAS_CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not HAS_CUDA, reason="no CUDA GPU on this machine")
needs_two_gpus = pytest.mark.skipif(not HAS_CUDA or torch.cuda.device_count() < 2, reason="needs two CUDA GPUs")


# ------------------------------------------------------------------------- the plan (CPU)


@pytest.mark.parametrize("device_type", ["cpu", "cuda"])
@pytest.mark.parametrize("n_rays", [0, -3])
def test_no_rays_launch_nothing(device_type, n_rays):
    plan = launch_plan(device_type, 0, n_rays, 10**9, num_threads=8)
    assert plan == LaunchPlan("none") and plan.n_chunks == 0


@pytest.mark.parametrize("threads", [1, 2, 16, 64])
@pytest.mark.parametrize("n_samples", [0, 1, 10**6, 10**9])
def test_cuda_inputs_take_one_launch_on_their_device(threads, n_samples):
    for index, current in [(0, 0), (1, 0), (3, 3), (2, 5)]:
        plan = launch_plan("cuda", index, 4096, n_samples, num_threads=threads, current_cuda_device=current,
                           min_samples_per_chunk=1)
        assert plan.path == "cuda" and plan.device_index == index
        assert plan.switch_device == (index != current)
        assert plan.bounds == () and plan.n_chunks == 1  # no CPU chunking, whatever the thread count


def test_cuda_device_without_index_is_the_current_device():
    plan = launch_plan("cuda", None, 10, current_cuda_device=2)
    assert plan == LaunchPlan("cuda", 2, False)


def test_small_cpu_launches_are_not_split():
    assert launch_plan("cpu", None, 4096, _launch.MIN_SAMPLES_PER_CHUNK * 2 - 1, num_threads=16) == LaunchPlan("cpu")
    assert launch_plan("cpu", None, 1, 10**9, num_threads=16) == LaunchPlan("cpu")  # one ray: one chunk
    assert launch_plan("cpu", None, 4096, 10**9, num_threads=1) == LaunchPlan("cpu")


def test_cpu_chunk_count_is_threads_rays_or_work_bound():
    m = _launch.MIN_SAMPLES_PER_CHUNK
    assert launch_plan("cpu", None, 4096, 3 * m, num_threads=16).n_chunks == 3  # work-bound
    assert launch_plan("cpu", None, 4096, 100 * m, num_threads=4).n_chunks == 4  # thread-bound
    assert launch_plan("cpu", None, 5, 100 * m, num_threads=16).n_chunks == 5  # ray-bound
    assert launch_plan("cpu", None, 7, 100 * m, num_threads=2).bounds == (0, 3, 7)


def test_the_chunk_threshold_is_read_at_call_time(monkeypatch):
    assert launch_plan("cpu", None, 100, 200, num_threads=4).path == "cpu"
    monkeypatch.setattr(_launch, "MIN_SAMPLES_PER_CHUNK", 1)  # what the bitwise-identity tests do
    assert launch_plan("cpu", None, 100, 200, num_threads=4).n_chunks == 4


@given(n_rays=st.integers(1, 10**7), n_samples=st.integers(0, 10**9), threads=st.integers(1, 256),
       per_chunk=st.integers(1, 10**6))
def test_cpu_chunks_cover_every_ray_once(n_rays, n_samples, threads, per_chunk):
    plan = launch_plan("cpu", None, n_rays, n_samples, num_threads=threads, min_samples_per_chunk=per_chunk)
    want = min(threads, n_rays, max(1, n_samples // per_chunk))
    assert plan.n_chunks == want
    if want == 1:
        assert plan == LaunchPlan("cpu")
        return
    b = plan.bounds
    assert plan.path == "cpu_chunked" and len(b) == want + 1 and b[0] == 0 and b[-1] == n_rays
    sizes = [hi - lo for lo, hi in zip(b, b[1:])]
    assert min(sizes) >= 1 and max(sizes) - min(sizes) <= 1  # contiguous, non-empty, balanced


@pytest.mark.parametrize("device_type", ["mps", "meta", "xpu", "cuda:0"])
def test_other_devices_are_rejected(device_type):
    with pytest.raises(ValueError, match="nerfkern runs on 'cpu' and 'cuda' tensors"):
        launch_plan(device_type, 0, 10, 10)


# ------------------------------------------------------------ launch() follows the plan


def _direct_entries(monkeypatch, on: bool) -> None:
    """Fresh launcher caches, with the CPU direct entry points on or off (``wp.launch`` only);
    the test's end restores the path and caches the process had."""
    monkeypatch.setattr(cpu, "_launchers", {})
    monkeypatch.setattr(cpu, "_cpu_entries", {})
    monkeypatch.setattr(warp_abi, "current", warp_abi.current)
    monkeypatch.setattr(warp_abi, "reason", warp_abi.reason)
    cpu.set_direct(on)


def _spy_launches(monkeypatch):
    """Record every ``wp.launch`` as ``(dim, ray_offset, device)``; CPU launches are forced
    through ``wp.launch`` (no direct entry points) so that each one is seen."""
    _direct_entries(monkeypatch, False)
    calls = []
    real = wp.launch

    def spy(kernel, dim, inputs, **kwargs):
        calls.append((dim, inputs[0], str(kwargs.get("device"))))
        return real(kernel, dim=dim, inputs=inputs, **kwargs)

    monkeypatch.setattr(wp, "launch", spy)
    return calls


@pytest.mark.parametrize("threads", [1, 3])
def test_cpu_launch_runs_the_planned_chunks(monkeypatch, threads):
    monkeypatch.setattr(_launch, "MIN_SAMPLES_PER_CHUNK", 1)
    b = ragged_batch([4, 0, 9, 2, 7, 1, 3], dtype=torch.float64, seed=2)
    plan = launch_plan("cpu", None, 7, b.n_samples, num_threads=threads)
    calls = _spy_launches(monkeypatch)
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        out = nerfkern.exclusive_sum(b.sigmas, b.packed_info)
    finally:
        torch.set_num_threads(old)
    if plan.path == "cpu_chunked":
        assert sorted((off, dim) for dim, off, _ in calls) == [(lo, hi - lo) for lo, hi in zip(plan.bounds, plan.bounds[1:])]
    else:
        assert calls == [(7, 0, "cpu")]
    torch.testing.assert_close(out, reference.exclusive_sum(b.sigmas, b.packed_info), rtol=0, atol=1e-15)


def _direct_path_calls():
    b = ragged_batch([40, 0, 90, 20, 70, 1, 30], dtype=torch.float32, seed=3)
    ts, te, s, rgb = ragged_batch([24] * 6, dtype=torch.float64, seed=4).batched()
    x = torch.rand(50, 3, dtype=torch.float32, generator=torch.Generator().manual_seed(5))
    yield "volume_render packed", lambda: _render_vjp(b.t_starts, b.t_ends, b.sigmas, b.rgbs, b.packed_info)
    yield "volume_render batched", lambda: _render_vjp(ts, te, s, rgb, None)
    yield "exclusive_sum", lambda: (nerfkern.exclusive_sum(b.sigmas, b.packed_info),)
    yield "positional_encoding", lambda: (nerfkern.positional_encoding(x, 5),)
    yield "sample_pdf", lambda: (nerfkern.sample_pdf(torch.cat([ts, te[:, -1:]], 1), s, 9),)


def _render_vjp(ts, te, s, rgb, packed_info):
    ts, te, s, rgb = (v.detach().requires_grad_() for v in (ts, te, s, rgb))
    kw = {} if packed_info is None else {"packed_info": packed_info}
    outs = nerfkern.volume_render(ts, te, s, rgb, **kw)
    g = torch.Generator().manual_seed(0)
    cot = [torch.randn(o.shape, generator=g, dtype=o.dtype) for o in outs]
    grads = torch.autograd.grad(outs, (ts, te, s, rgb), cot)
    return (*outs, *grads)


@pytest.mark.parametrize("threads", [1, 2])
def test_direct_cpu_entry_points_match_wp_launch_bitwise(monkeypatch, threads):
    """The launcher's direct CPU calls (its own argument-struct packer) give the same bits as
    ``wp.launch``, unsplit and split into chunks (``MIN_SAMPLES_PER_CHUNK = 1``)."""
    monkeypatch.setattr(_launch, "MIN_SAMPLES_PER_CHUNK", 1)
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        results = {}
        for on in (False, True):
            _direct_entries(monkeypatch, on)
            results[on] = {name: call() for name, call in _direct_path_calls()}
            entries = [e for e in cpu._cpu_entries.values() if e is not None]
            if on:  # every launch went through a checked direct entry
                assert entries and all(e.checked for e in entries)
                assert all(e is not None for e in cpu._cpu_entries.values())
            else:
                assert entries == []
    finally:
        torch.set_num_threads(old)
    for name in results[False]:
        for a, b in zip(results[False][name], results[True][name]):
            assert torch.equal(a, b), name


# ------------------------------------------------ Warp's private pieces, checked at import


def test_this_warp_passes_the_checks_where_its_release_is_tested():
    abi, why = warp_abi.check_warp()
    if warp_abi.release_series(wp.config.version) in warp_abi.TESTED_WARP_VERSIONS:
        assert abi is not None and why == ""
        assert abi.offsets["data"] == 0 and abi.offsets["ndim"] > abi.offsets["strides"]
    else:
        assert abi is None and wp.config.version in why


@pytest.mark.parametrize("version", ["1.18.2", "2.0.0", "0.9", "", "dev"])
def test_an_untested_warp_release_selects_wp_launch(version):
    abi, why = warp_abi.check_warp(version=version)
    assert abi is None and "not a tested release" in why


class _ReorderedArray(ctypes.Structure):  # strides before shape: a layout the packer must not trust
    _fields_ = [("data", ctypes.c_uint64), ("grad", ctypes.c_uint64), ("strides", ctypes.c_int32 * 4),
                ("shape", ctypes.c_int32 * 4), ("ndim", ctypes.c_uint16), ("flags", ctypes.c_uint16)]


class _WiderArray(ctypes.Structure):  # eight dims instead of four
    _fields_ = [("data", ctypes.c_uint64), ("grad", ctypes.c_uint64), ("shape", ctypes.c_int32 * 8),
                ("strides", ctypes.c_int32 * 8), ("ndim", ctypes.c_uint16), ("flags", ctypes.c_uint16)]


@pytest.mark.parametrize("array_t", [_ReorderedArray, _WiderArray, int])
def test_a_changed_array_layout_selects_wp_launch(array_t):
    version = "1.20.0"
    abi, why = warp_abi.check_warp(version=version, array_t=array_t)
    assert abi is None and "array" in why


def test_a_missing_launch_class_selects_wp_launch(monkeypatch):
    monkeypatch.setattr(warp_abi, "_LAUNCH_MODULES", ("warp._no_such_module",))
    abi, why = warp_abi.check_warp(version="1.20.0")
    assert abi is None and "Launch" in why


def test_a_failed_check_launches_through_wp_launch_logs_once_and_gives_the_same_bits(monkeypatch, caplog):
    """Every op of ``_direct_path_calls`` on the direct path, then with the checks failed (an
    untested release): one debug line, no entry point used, every launch through
    ``wp.launch``, the same bits."""
    monkeypatch.setattr(_launch, "MIN_SAMPLES_PER_CHUNK", 1)
    _direct_entries(monkeypatch, True)
    direct = {name: call() for name, call in _direct_path_calls()}
    assert any(e is not None for e in cpu._cpu_entries.values())
    seen = []
    real = wp.launch
    monkeypatch.setattr(wp, "launch", lambda *a, **kw: (seen.append(1), real(*a, **kw)))
    cpu._cpu_entries.clear()
    cpu._launchers.clear()
    with caplog.at_level(logging.DEBUG, logger="nerfkern.launch"):
        warp_abi.select(*warp_abi.check_warp(version="1.0.0"))
        fallback = {name: call() for name, call in _direct_path_calls()}
        fallback_again = {name: call() for name, call in _direct_path_calls()}
    lines = [r for r in caplog.records if r.name == "nerfkern.launch"]
    assert len(lines) == 1 and lines[0].levelno == logging.DEBUG
    assert "wp.launch" in lines[0].getMessage() and "1.0.0" in lines[0].getMessage()
    assert warp_abi.current is None and seen
    assert cpu._cpu_entries and all(e is None for e in cpu._cpu_entries.values())
    for name in direct:
        for a, b, c in zip(direct[name], fallback[name], fallback_again[name]):
            assert torch.equal(a, b) and torch.equal(a, c), name


def test_direct_path_can_be_switched_off_by_environment():
    code = ("import nerfkern._launch as L; "
            "print(L.warp_abi.current is None, L.warp_abi.reason)")
    env = {**os.environ, "NERFKERN_DIRECT": "0"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "NERFKERN_DIRECT=0"]


# ------------------------------------------------------------------ arguments by name


def test_launch_by_name_matches_the_positional_form():
    b = ragged_batch([4, 0, 9, 2], dtype=torch.float64, seed=6)
    out_pos, out_kw = (torch.full_like(b.sigmas, -1.0) for _ in range(2))
    info = _launch.arr(b.packed_info)
    _launch.launch(K.scan_fwd_kernel, 4, [info, 0, b.sigmas, 0, 0, out_pos], b.sigmas.device, b.n_samples)
    names = _launch.kernel_params(K.scan_fwd_kernel)[1:]
    _launch.launch(K.scan_fwd_kernel, 4, dict(zip(names, [info, 0, b.sigmas, 0, 0, out_kw])), b.sigmas.device,
                   b.n_samples)
    assert torch.equal(out_pos, out_kw) and not torch.equal(out_kw, torch.full_like(out_kw, -1.0))


def test_launch_by_name_rejects_missing_and_unknown_parameters():
    b = ragged_batch([3], dtype=torch.float32, seed=7)
    names = list(_launch.kernel_params(KR.volume_render_transmit_kernel))
    full = {n: b.sigmas.clone() for n in names}
    _launch.launch_elementwise(KR.volume_render_transmit_kernel, 3, full, b.sigmas.device)
    missing = dict(full)
    del missing[names[1]]
    with pytest.raises(TypeError, match=f"missing \\['{names[1]}'\\]"):
        _launch.launch_elementwise(KR.volume_render_transmit_kernel, 3, missing, b.sigmas.device)
    with pytest.raises(TypeError, match="unknown \\['sigma'\\]"):
        _launch.launch_elementwise(KR.volume_render_transmit_kernel, 3, {**full, "sigma": b.sigmas}, b.sigmas.device)


def test_launch_rejects_other_devices_before_launching(monkeypatch):
    calls = _spy_launches(monkeypatch)
    x = torch.zeros(3, dtype=torch.float32)
    with pytest.raises(ValueError, match="got device type 'meta'"):
        _launch.launch(K.scan_fwd_kernel, 1, [_launch.arr(torch.empty((0, 2), dtype=torch.int64)), 3, x, 0, 0, x],
                       torch.device("meta"), 3)
    assert calls == []


@pytest.mark.parametrize("index, current, guarded", [(None, 0, False), (0, 0, False), (1, 0, True), (0, 1, True)])
def test_cuda_inputs_never_reach_the_cpu_machinery(monkeypatch, index, current, guarded):
    """Both launchers, given a CUDA device (faked: CPU tensors, torch's CUDA calls stubbed),
    launch once through the CUDA path on the input's device, inside a device guard exactly
    when that is not torch's current device, and never call the CPU machinery (direct entry
    points, chunking, the OpenMP team, the thread pool) however large the work."""
    launched, guards = [], []

    def boom(*args, **kwargs):
        raise AssertionError("CPU machinery called for a CUDA input")

    @contextlib.contextmanager
    def guard(i):
        guards.append(i)
        yield

    monkeypatch.setattr(cuda, "launch_cuda", lambda k, dim, values, i: launched.append((dim, i, len(values))))
    monkeypatch.setattr(torch.cuda, "current_device", lambda: current)
    monkeypatch.setattr(torch.cuda, "device", guard)
    for name in ("run_rays", "run_elementwise", "cpu_launcher", "cpu_call", "run_chunks", "get_team", "get_pool"):
        monkeypatch.setattr(cpu, name, boom)
    dev = torch.device("cuda") if index is None else torch.device("cuda", index)
    x = torch.zeros(8, dtype=torch.float32)
    empty = _launch.arr(torch.empty((0, 2), dtype=torch.int64))
    _launch.launch(K.scan_fwd_kernel, 2, [empty, 4, x, 0, 0, x], dev, 10**9)
    _launch.launch_elementwise(KR.volume_render_transmit_kernel, 8, [x, x, x, x, x], dev, 10**9)
    want = current if index is None else index
    assert launched == [(2, want, 7), (8, want, 5)]
    assert guards == ([want, want] if guarded else [])


# ---------------------------------------------------------------- on a GPU (skipped here)


def _render_inputs(device, seed=0):
    b = ragged_batch([6] * 64, dtype=torch.float32, seed=seed)
    return [t.to(device) for t in b.batched()]


@needs_cuda
def test_cuda_launch_goes_to_the_current_stream_graph_capture():
    """A launch on any stream but the capturing (current) one fails or escapes the graph; the
    replayed graph recomputes from new inputs only if the kernel was captured."""
    dev = torch.device("cuda", torch.cuda.current_device())
    static = _render_inputs(dev)
    previous = V.set_value_checks(False)  # value checks sync, which a capture forbids
    try:
        side = torch.cuda.Stream(dev)
        side.wait_stream(torch.cuda.current_stream(dev))
        with torch.cuda.stream(side):
            nerfkern.volume_render(*static)  # warm-up: loads the Warp module outside the capture
        torch.cuda.current_stream(dev).wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, stream=side):  # the warmed-up stream: its wp.Stream already exists
            out = nerfkern.volume_render(*static)
        for seed in (1, 2):
            for dst, src in zip(static, _render_inputs(dev, seed)):
                dst.copy_(src)
            graph.replay()
            torch.cuda.synchronize(dev)
            want = reference.volume_render(*static)
            for got, ref in zip(out, want):
                torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
    finally:
        V.set_value_checks(previous)


@needs_cuda
def test_cuda_launch_on_a_side_stream_is_ordered_with_torch_work():
    dev = torch.device("cuda", torch.cuda.current_device())
    side = torch.cuda.Stream(dev)
    with torch.cuda.stream(side):
        ts, te, s, rgb = _render_inputs(dev, seed=3)  # written on the side stream
        s = s * 2.0  # queued just before the launch, on the same stream
        out = nerfkern.volume_render(ts, te, s, rgb)
        want = reference.volume_render(ts, te, s, rgb)
    side.synchronize()
    for got, ref in zip(out, want):
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)


@needs_two_gpus
def test_cuda_inputs_on_device_1_run_there_and_keep_the_current_device():
    torch.cuda.set_device(0)
    dev = torch.device("cuda", 1)
    ts, te, s, rgb = _render_inputs(dev, seed=5)
    s.requires_grad_()
    out = nerfkern.volume_render(ts, te, s, rgb)
    assert torch.cuda.current_device() == 0  # the launch on device 1 handed device 0 back
    (g,) = torch.autograd.grad(out.colors.sum() + out.weights.sum(), s)
    assert torch.cuda.current_device() == 0
    assert all(t.device == dev for t in (*out, g))
    s_ref = s.detach().clone().requires_grad_()
    want = reference.volume_render(ts, te, s_ref, rgb)
    (g_ref,) = torch.autograd.grad(want.colors.sum() + want.weights.sum(), s_ref)
    for got, ref in zip((*out, g), (*want, g_ref)):
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)


def test_bench_launch_records_and_replays_every_launch_on_both_paths(monkeypatch):
    """bench_launch's counter sees volume_render's four launches (two element-wise transmit
    passes, the forward and backward scans); replaying them on either path gives the outputs
    the call made."""
    from nerfkern.bench import bench_launch

    _direct_entries(monkeypatch, True)
    ts, te, s, rgb = ragged_batch([12] * 5, dtype=torch.float32, seed=8).batched()
    s.requires_grad_()
    holder = {}

    def call():
        out = nerfkern.volume_render(ts, te, s, rgb)
        holder["out"] = out
        out.colors.sum().backward()

    records = bench_launch.record_launches(call)
    assert [r[0] is cpu.run_rays for r in records] == [False, True, False, True]
    weights = holder["out"].weights.detach().clone()
    use = bench_launch._paths()
    for path in ("wp.launch", "direct"):
        use(path)
        holder["out"].weights.detach().fill_(-1.0)
        bench_launch.replay(records[:2])()
        assert torch.equal(holder["out"].weights.detach(), weights), path
    assert warp_abi.current is not None  # "direct" last: the checked pieces are back
