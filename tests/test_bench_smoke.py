"""Every benchmark case runs at tiny size (its numbers are not checked here: speed targets
live in bench/, never in unit tests)."""

import pytest

bench_run = pytest.importorskip("bench.run", reason="run from a repository checkout (bench/ is not installed)")


def test_every_benchmark_case_runs_quick(capsys):
    rows, bandwidth = bench_run.run(quick=True)
    assert bandwidth > 0
    names = {row["name"] for row in rows}
    assert {"volume_render forward", "volume_render forward+backward"} <= names
    for row in rows:
        assert {"warp", "torch eager"} <= set(row["results"]), row["name"]
        for label, r in row["results"].items():
            assert r["time"] > 0 and r["memory"] >= 0, (row["name"], label)
    table = bench_run.markdown(rows, bandwidth, "python -m bench.run --quick")
    assert table.count("\n| ") >= len(rows)


def test_bench_cli_rejects_bad_arguments():
    with pytest.raises(SystemExit):
        bench_run.main(["--repeat", "0"])
