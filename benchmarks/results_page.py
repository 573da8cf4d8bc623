"""Write benchmarks/RESULTS.md from the benchmark records: one page, the current headline per
benchmark.

    python -m benchmarks.results_page [--history FILE ...] [--out benchmarks/RESULTS.md]

Reads the JSONL histories that `python -m benchmarks.run` appends to (default
~/.cache/mjxgrip/bench/history.jsonl; several `--history` files are merged) and keeps, per
benchmark, record name, variant (e.g. the batch size), card and size, the latest record (by its
UTC time; on a tie the one read last). Each row gives the card (device kind and count), commit,
date, compile and run time, throughput, the ratio where there is one and the quality check
(`benchmarks/suite.py` HEADLINES says which fields). A benchmark without records says so.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from benchmarks import suite

COLUMNS = (
    "benchmark",
    "record",
    "card",
    "size",
    "commit",
    "date",
    "compile_s",
    "run_s",
    "throughput",
    "ratio",
    "quality",
)
NO_RECORD = "no record yet"


def load_records(paths) -> list[dict]:
    """Every record of the JSONL files in `paths` (missing files are skipped), in file order.

    Raises:
      ValueError: a line that is not a JSON object with a "name", naming file and line.
    """
    out = []
    for path in paths:
        path = Path(path)
        if not path.is_file():
            continue
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except ValueError as e:
                raise ValueError(f"{path}:{i}: not a JSON line ({e})") from None
            if not isinstance(rec, dict) or "name" not in rec:
                raise ValueError(f"{path}:{i}: not a benchmark record (no 'name')")
            out.append(rec)
    return out


def _get(rec: dict, dotted: str):
    v = rec
    for part in dotted.split("."):
        if not isinstance(v, dict) or part not in v:
            return None
        v = v[part]
    return v


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list | dict):
        return json.dumps(v, separators=(",", ":"))
    return str(v)


def _benchmark(rec: dict) -> str:
    return rec.get("benchmark") or rec["name"].split("/")[0]


def _card(rec: dict) -> str:
    """The device kind and count; for a C MuJoCo record the host's CPU cores (and its card)."""
    dev = rec.get("device")
    if not isinstance(dev, dict):
        return str(dev or "")
    kind, count = dev.get("device_kind", ""), dev.get("device_count", 1)
    card = f"{kind} x{count}" if count and count > 1 else str(kind)
    if rec.get("engine") == "c-mujoco":
        cores = f"{rec.get('threads') or dev.get('cpu_count')} CPU threads"
        return cores if kind == "cpu" else f"{cores} ({card} host)"
    return card


def _variant(rec: dict) -> str:
    fields = suite.headline(rec["name"]).variant
    parts = [f"{f}={_fmt(_get(rec, f))}" for f in fields if _get(rec, f) not in (None, "")]
    return rec["name"] + (f" ({', '.join(parts)})" if parts else "")


def latest(records: list[dict]) -> list[dict]:
    """The latest record per (benchmark, record name and variant, card, size), in the order of
    the suite's benchmarks (others after, by name)."""
    best: dict[tuple, tuple[str, int, dict]] = {}
    for i, rec in enumerate(records):
        key = (_benchmark(rec), _variant(rec), _card(rec), str(rec.get("size", "")))
        when = str(rec.get("utc", ""))
        if key not in best or (when, i) >= best[key][:2]:
            best[key] = (when, i, rec)
    order = {b.name: i for i, b in enumerate(suite.BENCHMARKS)}
    keys = sorted(best, key=lambda k: (order.get(k[0], len(order)), k))
    return [best[k][2] for k in keys]


def row(rec: dict) -> dict[str, str]:
    """A record's table row: {column: text}."""
    h = suite.headline(rec["name"])
    thr = _get(rec, h.throughput) if h.throughput else None
    ratio = _get(rec, h.ratio) if h.ratio else None
    quality = ", ".join(f"{q}={_fmt(_get(rec, q))}" for q in h.quality if _get(rec, q) is not None)
    if "run_s_median" in rec:
        run_s = f"{_fmt(rec['run_s_median'])} (min {_fmt(rec.get('run_s_min'))})"
    else:
        run_s = _fmt(rec.get("wall_s"))
    return {
        "benchmark": _benchmark(rec),
        "record": _variant(rec),
        "card": _card(rec),
        "size": _fmt(rec.get("size")),
        "commit": _fmt(rec.get("commit")),
        "date": str(rec.get("utc", ""))[:10],
        "compile_s": _fmt(rec.get("compile_s")),
        "run_s": run_s,
        "throughput": f"{_fmt(thr)} {h.throughput.removesuffix('_per_s')}/s" if thr else "",
        "ratio": f"{h.ratio.split('.')[-1]} = {_fmt(ratio)}" if ratio is not None else "",
        "quality": quality,
    }


def rows(records: list[dict]) -> list[dict[str, str]]:
    """The page's rows in the suite's order: each benchmark's latest records, or one row saying
    it has none; then records of benchmarks not in the suite."""
    by_bench: dict[str, list[dict[str, str]]] = {}
    for r in latest(records):
        by_bench.setdefault(_benchmark(r), []).append(row(r))
    out = []
    for b in suite.BENCHMARKS:
        empty = {c: "" for c in COLUMNS} | {"benchmark": b.name, "record": NO_RECORD}
        out += by_bench.pop(b.name, None) or [empty]
    for extra in by_bench.values():
        out += extra
    return out


def render(records: list[dict], sources=()) -> str:
    """The whole page (Markdown)."""

    def cell(text: str) -> str:
        return text.replace("|", "\\|")

    lines = [
        "# Benchmark results",
        "",
        "Generated by `python -m benchmarks.results_page` from the records that",
        "`python -m benchmarks.run` appends to its JSONL history; do not edit by hand. Per",
        "benchmark, record and card the latest record. Compare speeds only on the same card",
        "(STYLE.md): the ratio, measured against its baseline in the same run, is the headline.",
        "Older results and the lab notes that went with them are in git history (before this",
        "page was generated); they were measured on older physics and are superseded.",
        "",
        "Benchmarks: `python -m benchmarks.run --list`. Times in seconds; run time is the",
        "median of the repeats (min in brackets), or the wall time of a one-off run.",
        "",
        "| " + " | ".join(COLUMNS) + " |",
        "|" + "---|" * len(COLUMNS),
    ]
    lines += ["| " + " | ".join(cell(r[c]) for c in COLUMNS) + " |" for r in rows(records)]
    if sources:
        lines += ["", "Records read: " + ", ".join(f"`{s}`" for s in sources) + "."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.results_page", description=__doc__)
    p.add_argument(
        "--history",
        action="append",
        default=None,
        help=f"JSONL records (repeatable; default {suite.default_history()})",
    )
    p.add_argument("--out", default=str(Path(__file__).with_name("RESULTS.md")))
    args = p.parse_args(argv)
    paths = [Path(h) for h in args.history or [suite.default_history()]]
    records = load_records(paths)
    Path(args.out).write_text(render(records, [p.name for p in paths if p.is_file()]))
    print(f"{args.out}: {len(records)} records from {len(paths)} file(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
