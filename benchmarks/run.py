"""The one benchmark runner: `python -m benchmarks.run [-f REGEX] [--out FILE] [--size S]`.

Benchmarks are data: each `benchmarks/bench_*.py` module defines `BENCHMARKS`, a dict of
name -> callable(size: str) -> list of records (see benchmarks.common.record). Each record is
printed as a human line and appended as one JSON line to `--out` (default benchmarks/history.jsonl).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import re
import sys
from pathlib import Path

# Benchmarks time the task preparation as a first run does: without the on-disk vision cache,
# unless MJXGRIP_CACHE_DIR names one (to time a cached run).
os.environ.setdefault("MJXGRIP_CACHE_DIR", "off")


def discover() -> dict:
    import benchmarks

    found = {}
    for mod in pkgutil.iter_modules(benchmarks.__path__):
        if mod.name.startswith("bench_"):
            module = importlib.import_module(f"benchmarks.{mod.name}")
            found.update(getattr(module, "BENCHMARKS", {}))
    return found


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("-f", "--filter", default=".*", help="regex on benchmark names")
    p.add_argument("--out", default=str(Path(__file__).with_name("history.jsonl")))
    p.add_argument("--size", default="full", choices=["tiny", "small", "full"])
    p.add_argument("--list", action="store_true")
    args = p.parse_args(argv)
    benches = discover()
    names = [n for n in sorted(benches) if re.search(args.filter, n)]
    if args.list or not names:
        print("\n".join(sorted(benches)) if args.list else f"no benchmark matches {args.filter!r}")
        return 0 if args.list else 1
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for name in names:
        print(f"== {name}", flush=True)
        for rec in benches[name](args.size):
            summary = {k: v for k, v in rec.items() if k not in ("versions", "device", "spec")}
            print("  " + json.dumps(summary), flush=True)
            with out.open("a") as f:
                f.write(json.dumps(rec) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
