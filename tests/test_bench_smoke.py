"""The benchmark runner's pieces, without running the suite: tests/test_install.py runs every
case at tiny size from an installed copy (its numbers are not checked there either: speed
targets live in bench/, never in unit tests)."""

import json

import pytest
import torch

from nerfkern.bench import bench_render, measure
from nerfkern.bench import run as bench_run
from nerfkern.bench.common import setting_value


def _rows():
    """Two synthetic rows as ``run`` returns them: one with targets (one met, one missed)."""
    res = {"warp": {"time": 0.002, "memory": 1 << 20}, "torch eager": {"time": 0.004, "memory": 8 << 20},
           "torch.compile": {"time": 0.0025, "memory": 2 << 20}}
    return [
        {"name": "op forward+backward", "size": "4x4", "bytes": 1 << 20, "fns": {}, "results": res,
         "targets": {"time vs torch eager": 0.4, "memory vs torch eager": 0.25}},
        {"name": "step", "size": "8 rays", "fns": {}, "results": {"warp": {"time": 0.01, "memory": 0}}},
    ]


def test_bench_cli_rejects_bad_arguments(tmp_path, capsys):
    no_markers = tmp_path / "notes.md"
    no_markers.write_text("no table here\n")
    for argv, message in [(["--repeat", "0"], "--repeat must be >= 1"), (["--device", "tpu"], "invalid choice: 'tpu'"),
                          (["--write", str(no_markers)], "has no <!-- bench:begin -->"),
                          (["--write", str(tmp_path / "missing.md")], "No such file")]:
        with pytest.raises(SystemExit) as exc:
            bench_run.main(argv)
        assert exc.value.code == 2
        assert message in capsys.readouterr().err, argv
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit) as exc:
            bench_run.main(["--device", "cuda"])
        assert exc.value.code == 2 and "no CUDA device available" in capsys.readouterr().err


def test_markdown_and_json_report_every_row_and_target():
    rows, bw = _rows(), 10e9
    table = bench_run.markdown(rows, bw, "nerfkern bench")
    lines = table.splitlines()
    assert "Command: `nerfkern bench`" in lines[0] and "copy bandwidth 10.0 GB/s" in lines[0]
    assert "| op forward+backward | 4x4 | warp | 2.00 | 0.50 | 0.80 | 1.0 | 19.1 |" in lines
    assert "| step | 8 rays | warp | 10.00 |  |  | 0.0 |  |" in lines
    assert "| time vs torch eager | op forward+backward | 4x4 | 0.40 | 0.50 | MISS |" in lines
    assert "| memory vs torch eager | op forward+backward | 4x4 | 0.25 | 0.12 | PASS |" in lines
    data = json.loads(json.dumps(bench_run.as_json(rows, bw, "nerfkern bench")))
    assert data["command"] == "nerfkern bench" and data["device"] == "cpu" and data["copy_bandwidth_gbs"] == 10.0
    assert len(data["rows"]) == 4
    warp = data["rows"][0]
    assert warp["case"] == "op forward+backward" and warp["size"] == "4x4" and warp["impl"] == "warp"
    assert warp["median_ms"] == pytest.approx(2.0) and warp["peak_mib"] == pytest.approx(1.0)
    assert warp["vs_eager"] == pytest.approx(0.5) and warp["vs_best_compile"] == pytest.approx(0.8)
    assert data["rows"][3]["vs_eager"] is None and data["rows"][3]["x_floor"] is None
    assert [(t["target"], t["pass"]) for t in data["targets"]] == [("time vs torch eager", False),
                                                                   ("memory vs torch eager", True)]


def test_write_replaces_only_the_table_and_json_is_written(tmp_path, monkeypatch, capsys):
    notes = tmp_path / "README.md"
    notes.write_text(f"head\n{bench_run.BEGIN}\nold table\n{bench_run.END}\ntail\n")
    out = tmp_path / "rows.json"
    seen = {}

    def fake_run(quick, only, repeat, device):
        seen.update(quick=quick, only=only, repeat=repeat, device=device)
        return _rows(), 10e9

    monkeypatch.setattr(bench_run, "run", fake_run)
    assert bench_run.main(["--quick", "--only", "render", "--repeat", "3", "--write", str(notes), "--json", str(out)]) == 0
    assert seen == {"quick": True, "only": ["render"], "repeat": 3, "device": "cpu"}
    text = notes.read_text()
    assert text.startswith(f"head\n{bench_run.BEGIN}\nMeasured ") and text.endswith(f"\n{bench_run.END}\ntail\n")
    assert "old table" not in text and "| op forward+backward | 4x4 | warp |" in text
    assert len(json.loads(out.read_text())["rows"]) == 4
    assert "| step | 8 rays | warp |" in capsys.readouterr().out


def test_timing_alternates_implementations_and_runs_the_interleaved_work_before_every_call():
    calls = []
    fns = {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}
    t = measure.time_interleaved(fns, repeat=3, warmup=2, before=lambda: calls.append("before"))
    assert set(t) == {"a", "b"} and all(v >= 0 for v in t.values())
    assert calls == ["before", "a", "before", "b"] * 5


def test_quick_render_cases_cover_every_kind_of_case():
    """``--quick`` keeps one tiny case of each layout x (forward, forward+backward, interleaved)."""
    full = {(kind, fwd, inter) for kind, _, _, fwd, _, inter in bench_render.SIZES}
    quick = bench_render._specs(quick=True)
    assert all((n_rays, n_samples) == bench_render.QUICK[kind] and targets is None
               for kind, n_rays, n_samples, _, targets, _ in quick)
    for kind, fwd, inter in full:
        assert any(k == kind and (f or not fwd) and (i or not inter) for k, _, _, f, _, i in quick), (kind, fwd, inter)


def test_mlp_work_runs_forward_and_backward():
    bench_render.mlp_work(32, "cpu", width=8)()


def test_profile_step_reports_the_ops_of_a_training_step(tmp_path):
    """The step profiler on a tiny run: nerfkern's ops are among the rows, the grouped self times
    add up to the rows' own, and the command line writes its JSON."""
    from nerfkern.bench import profile_step
    from nerfkern.nerf.scene import make_scene

    scene = make_scene(tmp_path / "scene", n_train=4, n_val=1, n_test=1, size=16, supersample=1)
    step_ms, rows = profile_step.profile("tiny", warmup=1, steps=2, threads=1, data=scene)
    names = {r["name"] for r in rows}
    assert step_ms > 0 and {"nerfkern::volume_render", "nerfkern::sample_pdf"} <= names
    # the autograd records of a call with gradients are named after the op
    assert {"nerfkern::volume_render [forward, autograd]", "nerfkern::volume_render [autograd node]"} <= names
    assert not any(n.startswith("GeneratedBackwardFor") for n in names)
    assert profile_step.label("GeneratedBackwardFor_nerfkern_hash_grid_encoding_default") == \
        "nerfkern::hash_grid_encoding [forward, autograd]"
    assert all(r["calls"] > 0 and r["total_ms"] >= r["self_ms"] - 1e-9 for r in rows)
    groups = profile_step.grouped(rows)
    assert sum(g["self_ms"] for g in groups) == pytest.approx(sum(r["self_ms"] for r in rows))
    assert {"compositing", "sampling"} <= {g["name"] for g in groups}
    out = tmp_path / "rows.json"
    assert profile_step.main(["--preset", "tiny", "--warmup", "1", "--steps", "1", "--data", str(scene), "--group",
                              "--json", str(out)]) == 0
    assert json.loads(out.read_text())["rows"]
    with pytest.raises(SystemExit):
        profile_step.main(["--steps", "0"])
    # --set: flat config names on the preset, values parsed as bool / int / float / str
    assert profile_step.main(["--preset", "tiny", "--warmup", "0", "--steps", "1", "--data", str(scene),
                              "--set", "autocast_bf16=false", "--set", "batch_rays=32", "--json", str(out)]) == 0
    assert [setting_value(v) for v in ("True", "false", "3", "0.5", "auto")] == [True, False, 3, 0.5, "auto"]
    with pytest.raises(SystemExit):
        profile_step.main(["--set", "autocast_bf16"])


def test_profile_step_runs_the_splat_preset(tmp_path):
    """The step profiler on a few steps of the splat preset: its trainer, the rasterizer's rows
    and their family."""
    from nerfkern.bench import profile_step
    from nerfkern.nerf.scene import make_scene

    scene = make_scene(tmp_path / "scene", n_train=3, n_val=1, n_test=1, size=16, supersample=1)
    step_ms, rows = profile_step.profile("splat", warmup=1, steps=2, threads=1, data=scene,
                                         overrides={"init_points": 200})
    names = {r["name"] for r in rows}
    assert step_ms > 0 and {"nerfkern::rasterize_to_pixels [forward, autograd]",
                            "nerfkern::rasterize_to_pixels_backward"} <= names
    groups = {g["name"] for g in profile_step.grouped(rows)}
    assert {"splat rasterizer", "splat projection and binning", "optimiser"} <= groups
    with pytest.raises(ValueError, match="CPU only"):
        profile_step.profile("splat", warmup=0, steps=1, data=scene, device="cuda")


def test_compare_step_alternates_two_variants(tmp_path, capsys):
    """The A/B step timer on a tiny run: both variants timed, B defaulting to the attributes'
    values after the warm-up; a setting that is not PATH=VALUE, or names no attribute, fails."""
    from nerfkern.bench import compare_step
    from nerfkern.nerf.scene import make_scene

    scene = make_scene(tmp_path / "scene", n_train=4, n_val=1, n_test=1, size=16, supersample=1)
    assert compare_step.main(["--preset", "tiny", "--warmup", "1", "--steps", "2", "--data", str(scene),
                              "--a", "model.field.autocast_bf16=true"]) == 0
    out = capsys.readouterr().out
    assert "A: model.field.autocast_bf16=True" in out and "B: model.field.autocast_bf16=False" in out
    assert "B/A" in out
    with pytest.raises(SystemExit):
        compare_step.main(["--a", "model.field.autocast_bf16"])
    with pytest.raises(AttributeError, match="no_such"):
        compare_step.main(["--preset", "tiny", "--warmup", "0", "--steps", "1", "--data", str(scene),
                           "--a", "model.no_such=1"])


def test_occ_refresh_compares_nerfaccs_update(tmp_path, capsys):
    """The refresh A/B on a tiny occupancy-grid run: both variants timed on the same grid (the
    bench itself checks they agree bit for bit), B evaluating no more points than A; a preset
    without an occupancy grid is refused before training."""
    from nerfkern.bench import occ_refresh
    from nerfkern.nerf.scene import make_scene

    scene = make_scene(tmp_path / "scene", n_train=4, n_val=1, n_test=1, size=16, supersample=1)
    small = {"grid_resolution": 8, "grid_update_every": 2, "grid_warmup_steps": 1, "batch_rays": 32,
             "autocast_bf16": False}
    flat = [a for k, v in small.items() for a in ("--set", f"{k}={v}")]
    assert occ_refresh.main(["--warmup", "2", "--rounds", "2", "--data", str(scene)] + flat) == 0
    out = capsys.readouterr().out
    assert "update step 2" in out and "B/A" in out and "the same grid, bit for bit" in out
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line[:2] in ("A ", "B ")}
    assert 0 < int(rows["B"][5]) <= int(rows["A"][5])  # points evaluated
    with pytest.raises(ValueError, match="no occupancy grid"):
        occ_refresh.compare("tiny", warmup=0, rounds=1, data=scene)
    with pytest.raises(SystemExit):
        occ_refresh.main(["--rounds", "0"])


def test_hash_grid_floor_counts_the_gathered_lines():
    from nerfkern.bench.bench_hashgrid import LINES_PER_CORNER_SET, gather_bytes

    # one point, one level of 8 rows of F = 2: x (12 B), 4.5 lines of 64 B, 2 outputs of 4 B
    assert LINES_PER_CORNER_SET * 64 == 288
    assert gather_bytes(1, 1, 8) == 12 + 288 + 8
    # backward: x again, the lines read and written, the cotangent, the whole gradient written
    assert gather_bytes(1, 1, 8, backward=True) == (12 + 288 + 8) + (12 + 2 * 288 + 8 + 4 * 8 * 2)
    assert gather_bytes(2**14, 12, 2**16) == int(12 * 2**14 + 288 * 2**14 * 12 + 8 * 2**14 * 12)


def test_thread_steps_times_every_thread_count_with_busy_processes(tmp_path, capsys):
    """The interleaved thread-count timer on a tiny run: every round times every thread count,
    the busy processes it started are gone afterwards, and the command line appends its JSON."""
    from nerfkern.bench import thread_steps
    from nerfkern.nerf.scene import make_scene

    scene = make_scene(tmp_path / "scene", n_train=4, n_val=1, n_test=1, size=16, supersample=1)
    res = thread_steps.measure("tiny", warmup=1, rounds=2, steps=1, threads=(1, 2), busy=1, data=scene)
    assert {t: len(v) for t, v in res["times"].items()} == {1: 2, 2: 2}
    assert all(ms > 0 for v in res["times"].values() for ms in v) and res["busy"] == 1
    procs = thread_steps.start_busy(2)
    thread_steps.stop_busy(procs)
    assert all(p.poll() is not None for p in procs)
    out = tmp_path / "t.jsonl"
    assert thread_steps.main(["--preset", "tiny", "--warmup", "0", "--rounds", "1", "--steps", "1", "--data", str(scene),
                              "--json", str(out)]) == 0
    assert "2 / 1 threads" in capsys.readouterr().out
    assert set(json.loads(out.read_text().splitlines()[-1])["times"]) == {"1", "2"}
    with pytest.raises(SystemExit):
        thread_steps.main(["--rounds", "0"])


def test_hash_grid_floor_entries_and_rows(capsys):
    """The floor benchmark's rows are the twin's rows in level-major order, and its command line
    prints every ratio at a tiny size."""
    from nerfkern.bench import hashgrid_floor
    from nerfkern.reference.hashgrid import hash_grid_encoding

    n, n_levels, log2_t, scale = 50, 3, 6, 1.5
    x = torch.rand(n, 3, generator=torch.Generator().manual_seed(0))
    rows = hashgrid_floor.level_rows(x, n_levels, 2**log2_t, scale)
    assert rows.shape == (8 * n * n_levels,) and 0 <= int(rows.min()) and int(rows.max()) < n_levels * 2**log2_t
    # a table whose value is the flat row index: the twin interpolates the same rows
    table = torch.arange(n_levels * 2**log2_t, dtype=torch.float64).reshape(n_levels, 2**log2_t, 1)
    enc = hash_grid_encoding(x.double(), table, hashgrid_floor.BASE, scale)  # [n, L]
    lvl = rows.reshape(n_levels, n, 8).double()
    assert torch.all((enc.T >= lvl.min(-1).values - 1e-9) & (enc.T <= lvl.max(-1).values + 1e-9))
    assert hashgrid_floor.main(["--points", "64", "--levels", "2", "--log2-t", "6", "--max-res", "32", "--rounds", "1",
                                "--threads", "1", "--no-compile"]) == 0  # (compiling the twin: minutes here)
    text = capsys.readouterr().out
    assert "practical floor" in text and "byte floor" in text and "torch.compile" not in text
    assert text.count("scalar kernels") == 2
    import nerfkern.hashgrid as HG

    assert HG._PAIRS is None  # the scalar entries set it back


def test_parse_overrides_reads_literals_and_keeps_strings():
    from nerfkern.bench.common import parse_overrides

    assert parse_overrides(["steps=900", "lr=1e-3", "ndc=True", "contraction=inf", "name=a=b"]) == {
        "steps": 900, "lr": 1e-3, "ndc": True, "contraction": "inf", "name": "a=b"}
    assert parse_overrides([]) == {}
