"""The benchmark suite's plumbing: the runner's list and flags, and the results page generated
from records (no benchmark is run here)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import results_page, run, suite

ROOT = Path(__file__).resolve().parents[1]


def _rec(name, utc, commit, *, kind="NVIDIA H100 80GB HBM3", size="full", **fields):
    return {
        "name": name,
        "benchmark": fields.pop("benchmark", name.split("/")[0]),
        "size": size,
        "commit": commit,
        "utc": utc,
        "device": {"backend": "gpu", "device_kind": kind, "device_count": 1},
        **fields,
    }


def test_run_list_names_every_benchmark_without_importing_them():
    res = subprocess.run(
        [sys.executable, "-m", "benchmarks.run", "--list"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )
    assert res.returncode == 0, res.stderr
    listed = [line.split()[0] for line in res.stdout.splitlines()]
    assert listed == [b.name for b in suite.BENCHMARKS]
    for name in ("grasp_ratio", "grasp_mjx", "engine_agreement", "workflow_default"):
        assert name in listed
    assert "--batches" in res.stdout and "--set" in res.stdout


def test_every_benchmark_target_and_flag_exists():
    fields = {f for f in suite.Options.__dataclass_fields__}
    for b in suite.BENCHMARKS:
        module, fn = b.target.split(":")
        assert (ROOT / (module.replace(".", "/") + ".py")).is_file(), b.target
        assert f"def {fn}(" in (ROOT / (module.replace(".", "/") + ".py")).read_text(), b.target
        assert set(b.flags) <= fields, b.name


def test_a_flag_no_selected_benchmark_reads_is_refused(capsys):
    with pytest.raises(SystemExit) as e:
        run.main(["-f", "^optimize_scan$", "--batches", "1024"])
    assert e.value.code == 2
    assert "--batches: not read by optimize_scan" in capsys.readouterr().err


def test_results_page_keeps_the_latest_record_per_benchmark_and_card(tmp_path):
    old_ratio = _rec(
        "grasp_ratio",
        "2026-12-01T10:00:00+00:00",
        "aaa1111",
        ratio_mjx_over_c=2.0,
        mjx_engine="mjx-jax",
    )
    new_ratio = _rec(
        "grasp_ratio",
        "2026-12-20T10:00:00+00:00",
        "bbb2222",
        ratio_mjx_over_c=3.25,
        mjx_engine="mjx-jax",
        best_batch=32768,
        wall_s=81.5,
    )
    mjx = _rec(
        "grasp_mjx",
        "2026-12-20T09:00:00+00:00",
        "bbb2222",
        benchmark="grasp_ratio",
        engine="mjx-jax",
        batch=8192,
        compile_s=12.5,
        run_s_median=0.5,
        run_s_min=0.45,
        rollouts_per_s=16384.0,
        success=8000,
        aligned=7000,
        sim_failures=0,
        nan_rollouts=0,
    )
    cpu_scan = _rec(
        "optimize_scan",
        "2026-12-21T00:00:00+00:00",
        "ccc3333",
        kind="cpu",
        size="tiny",
        compile_s=3.0,
        run_s_median=0.001,
        run_s_min=0.0009,
        generations_per_s=20000.0,
        best_fitness=4.4,
        nan_count=0,
    )
    c = _rec(
        "grasp_c",
        "2026-12-20T08:00:00+00:00",
        "bbb2222",
        engine="c-mujoco",
        threads=16,
        batch=4096,
        rollouts_per_s=5000.0,
    )
    hist = tmp_path / "history.jsonl"
    # the newest ratio first in the file: the time decides, not the order
    lines = [new_ratio, mjx, old_ratio, cpu_scan, c]
    hist.write_text("".join(json.dumps(r) + "\n" for r in lines))
    out = tmp_path / "RESULTS.md"
    assert results_page.main(["--history", str(hist), "--out", str(out)]) == 0
    page = out.read_text()
    table = [line for line in page.splitlines() if line.startswith("| ")][1:]
    cells = [[c.strip() for c in line.strip("|").split(" | ")] for line in table]
    rows = {(c[0], c[1]): dict(zip(results_page.COLUMNS, c, strict=True)) for c in cells}

    ratio = rows[("grasp_ratio", "grasp_ratio (mjx_engine=mjx-jax)")]
    assert ratio["commit"] == "bbb2222" and ratio["date"] == "2026-12-20"
    assert ratio["ratio"] == "ratio_mjx_over_c = 3.25"
    assert ratio["card"] == "NVIDIA H100 80GB HBM3" and ratio["run_s"] == "81.5"
    assert "aaa1111" not in page  # the superseded record
    mjx_row = rows[("grasp_ratio", "grasp_mjx (engine=mjx-jax, batch=8192)")]
    assert mjx_row["compile_s"] == "12.5" and mjx_row["run_s"] == "0.5 (min 0.45)"
    assert mjx_row["throughput"] == "1.638e+04 rollouts/s"
    assert mjx_row["quality"] == "success=8000, aligned=7000, sim_failures=0, nan_rollouts=0"
    scan = rows[("optimize_scan", "optimize_scan")]
    assert scan["card"] == "cpu" and scan["size"] == "tiny"
    assert scan["quality"] == "best_fitness=4.4, nan_count=0"
    # C MuJoCo runs on the host's cores, not on the card
    assert rows[("grasp_c", "grasp_c (batch=4096)")]["card"] == (
        "16 CPU threads (NVIDIA H100 80GB HBM3 host)"
    )
    # every other benchmark of the suite has its row, saying it has no record
    assert rows[("grasp_scale", results_page.NO_RECORD)]["commit"] == ""
    assert {c[0] for c in cells} == {b.name for b in suite.BENCHMARKS}
    assert len(cells) == len(suite.BENCHMARKS) - 3 + 4


def test_results_page_names_a_bad_line(tmp_path):
    hist = tmp_path / "h.jsonl"
    hist.write_text('{"name": "grasp_c"}\nnot json\n')
    with pytest.raises(ValueError, match=r"h.jsonl:2: not a JSON line"):
        results_page.load_records([hist])


def test_committed_results_page_is_the_generator_s_output_format():
    page = (ROOT / "benchmarks" / "RESULTS.md").read_text()
    assert page.startswith(
        "# Benchmark results\n\nGenerated by `python -m benchmarks.results_page`"
    )
    assert "| " + " | ".join(results_page.COLUMNS) + " |" in page
