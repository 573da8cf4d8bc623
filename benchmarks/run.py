"""The one benchmark runner.

    python -m benchmarks.run --list
    python -m benchmarks.run -f REGEX [--size tiny|small|full] [--out FILE] [flags]

The benchmarks are the table in `benchmarks/suite.py`. Each record is printed as a JSON line
(without its device, versions and spec blocks) and appended to `--out` (default
~/.cache/mjxgrip/bench/history.jsonl, outside the repository); `python -m benchmarks.results_page`
turns that history into benchmarks/RESULTS.md. A flag that no selected benchmark reads is an
error. Benchmarks time the task preparation as a first run does, without the on-disk vision
cache, unless MJXGRIP_CACHE_DIR names one.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

from benchmarks import suite


def _ints(text: str) -> tuple[int, ...]:
    try:
        out = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma list of integers") from None
    if not out or min(out) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: give positive integers, e.g. 1024,8192")
    return out


def _pair(text: str) -> tuple[int, int]:
    out = _ints(text)
    if len(out) != 2:
        raise argparse.ArgumentTypeError(f"{text!r}: give DESIGNS,PERTURBATIONS, e.g. 32,512")
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.run",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("-f", "--filter", default=".*", help="regex on benchmark names")
    p.add_argument("--list", action="store_true", help="list the benchmarks and their flags")
    p.add_argument("--size", default="full", choices=suite.SIZES)
    p.add_argument("--out", default=None, help=f"JSONL history (default {suite.default_history()})")
    g = p.add_argument_group("benchmark flags (see benchmarks/suite.py Options)")
    g.add_argument("--impl", help="MJX implementation jax|warp (engine_agreement: jax,warp)")
    g.add_argument("--batches", type=_ints, help="MJX batch sizes, e.g. 8192,32768")
    g.add_argument("--c-batch", type=int, dest="c_batch", help="the C MuJoCo batch")
    g.add_argument("--scale", type=_pair, help="grasp_scale per-device DESIGNS,PERTURBATIONS")
    g.add_argument("--devices", type=_ints, help="grasp_scale device counts, e.g. 1,2,4")
    g.add_argument("--templates", type=_ints, help="vision_match template counts, e.g. 36,360")
    g.add_argument("--hbm-gbs", type=float, dest="hbm_gbs", help="HBM bandwidth (GB/s)")
    g.add_argument("--generations", type=int, help="workflow_default generations")
    g.add_argument(
        "--set", action="append", default=[], dest="sets", metavar="SECTION.KEY=VALUE",
        help="task override (workflow_default, task_context); repeatable",
    )  # fmt: skip
    g.add_argument("--keep-report", dest="keep_report", help="keep workflow_default's report here")
    g.add_argument("--stacks", help="workflow_default: write the main thread's stack spans here")
    g.add_argument("--variants", type=lambda s: tuple(s.split(",")), help="sim_sensitivity")
    return p


def flag(field: str) -> str:
    """The command-line flag of an Options field."""
    return "--set" if field == "sets" else "--" + field.replace("_", "-")


def list_text() -> str:
    width = max(len(b.name) for b in suite.BENCHMARKS)
    lines = []
    for b in suite.BENCHMARKS:
        flags = " ".join(flag(f) for f in b.flags)
        lines.append(f"{b.name:<{width}}  {b.summary}" + (f"  [{flags}]" if flags else ""))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = build_parser()
    args = vars(p.parse_args(argv))
    if args.pop("list"):
        print(list_text())
        return 0
    pattern, out = args.pop("filter"), args.pop("out")
    args["sets"] = tuple(args["sets"])
    opts = suite.Options(**{k: v for k, v in args.items() if v is not None})
    chosen = [b for b in suite.BENCHMARKS if re.search(pattern, b.name)]
    if not chosen:
        p.error(f"no benchmark matches {pattern!r} (see --list)")
    read = {f for b in chosen for f in b.flags}
    unread = [f for f in opts.given() if f not in read]
    if unread:
        names = ", ".join(flag(f) for f in unread)
        p.error(f"{names}: not read by {', '.join(b.name for b in chosen)} (see --list)")
    os.environ.setdefault("MJXGRIP_CACHE_DIR", "off")
    out = Path(out) if out else suite.default_history()
    out.parent.mkdir(parents=True, exist_ok=True)
    for bench in chosen:
        print(f"== {bench.name}", flush=True)
        given = {k: v for k, v in opts.given().items() if k in bench.flags}
        for rec in bench.load()(opts):
            rec = {"benchmark": bench.name, "size": opts.size, "flags": given, **rec}
            summary = {k: v for k, v in rec.items() if k not in ("versions", "device", "spec")}
            print("  " + json.dumps(summary), flush=True)
            with out.open("a") as f:
                f.write(json.dumps(rec) + "\n")
    print(f"records appended to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
