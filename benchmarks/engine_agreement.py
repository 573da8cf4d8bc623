"""Engine agreement on new ground: C MuJoCo against MJX (JAX and/or Warp) on four finger families
x two perturbation grids that no test uses (issue 58, item 5).

For each family and grid it reports the fraction of identical aligned flags between C MuJoCo and
each MJX implementation, the three engines' capability boxes (half-widths in mm, mm, deg) and
success/aligned counts, and each engine's wall time for the batch (compile separate).

    python -m benchmarks.engine_agreement --impls jax,warp --out DIR
    python -m benchmarks.run -f engine_agreement [--impl jax,warp] [--size tiny]

The first writes DIR/engine_agreement.json and prints one line per family x grid x
implementation; the second appends one record (the rows, and the least and mean share of
identical aligned flags over them) to the benchmark history. "tiny" runs the flat family on
grid A only.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks.common import record
from mjxgrip import config, geometry, grasp
from mjxgrip import scene as scene_lib

FAMILIES = {
    "flat": {"cut": "flat"},
    "v70": {"cut": "v", "cutangle_deg": 70.0, "cutdepth_mm": 5.0},
    "flat_v": {"cut": "flat_v", "cutangle_deg": 80.0, "cutdepth_mm": 5.0, "cutfill": 0.3},
    "trapezoid": {
        "cut": "trapezoid",
        "cutwidth_mm": 4.0,
        "cutdepth_mm": 3.5,
        "wallangle1_deg": 30.0,
        "wallangle2_deg": 40.0,
    },
}
GRIDS = {
    "A": {"x_mm": (-1.5, 1.5, 3), "y_mm": (-3.0, 3.0, 7), "theta_deg": (-6.0, 6.0, 5)},
    "B": {"x_mm": (-2.5, 2.5, 3), "y_mm": (-1.5, 1.5, 5), "theta_deg": (-9.0, 9.0, 7)},
}


def _grid(task, grid):
    t = config.apply_overrides(task, {"perturb": grid})
    perts, shape = grasp.grid_perturbations(t.perturb)
    return t, perts, shape


def _box_mm_deg(aligned, shape, spec):
    box = np.asarray(grasp.capability_box(np.asarray(aligned).reshape(shape), spec))
    return [
        round(float(box[0]) * 1e3, 3),
        round(float(box[1]) * 1e3, 3),
        round(math.degrees(float(box[2])), 3),
    ]


def _outcomes(sc, task, snaps, stroke, shape):
    out = grasp.classify_host(sc, task, snaps, stroke, nominal=grasp.grid_centre(shape))
    return np.asarray(out.aligned[0]), np.asarray(out.status[0])


def run(impls, out_dir=None, families=None, grids=None):
    """Compare C MuJoCo with each MJX implementation in `impls` on `families` x `grids` (names
    in FAMILIES and GRIDS; default all); returns the record (and writes it under `out_dir`)."""
    base = config.load_task()
    rows = []
    for fam in families or FAMILIES:
        finger = FAMILIES[fam]
        task = config.apply_overrides(base, {"finger": finger})
        sc = scene_lib.build_scene(task)
        params = jax.tree_util.tree_map(
            lambda x: np.asarray(x)[None], geometry.FingerParams.from_spec(task.finger)
        )
        grids_here = {g: _grid(task, GRIDS[g]) for g in grids or GRIDS}
        allp = np.concatenate([p for _, p, _ in grids_here.values()])
        t0 = time.perf_counter()
        c_snaps = grasp.simulate_c(sc, task, params, allp)
        c_s = time.perf_counter() - t0
        results = {"c": (c_snaps, c_s, 0.0)}
        for impl in impls:
            mx = grasp.put_model(sc.model, impl)
            fn = jax.jit(
                lambda f, p, mx=mx, impl=impl, sc=sc, task=task: grasp.simulate_designs_mjx(
                    mx, sc, task, f, p, impl=impl
                )
            )
            t0 = time.perf_counter()
            lowered = fn.lower(params, allp).compile()
            compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            snaps = jax.block_until_ready(lowered(params, allp))
            run_s = time.perf_counter() - t0
            snaps = grasp.Snapshots(*(np.asarray(x, np.float64) for x in snaps))
            results[impl] = (snaps, run_s, compile_s)
        start = 0
        for g, (gtask, perts, shape) in grids_here.items():
            sl = slice(start, start + len(perts))
            start += len(perts)
            per = {}
            for eng, (snaps, run_s, compile_s) in results.items():
                part = grasp.Snapshots(*(x[:, sl] for x in snaps))
                al, st = _outcomes(sc, gtask, part, params.stroke, shape)
                per[eng] = {
                    "aligned": int(al.sum()),
                    "success": int((st == grasp.Status.SUCCESS).sum()),
                    "sim_failures": int((st == grasp.Status.SIM_FAILURE).sum()),
                    "box_mm_mm_deg": _box_mm_deg(al, shape, gtask.perturb),
                    "flags": al,
                    "run_s_batch": round(run_s, 3),
                    "compile_s": round(compile_s, 3),
                }
            for eng in per:
                if eng != "c":
                    per[eng]["identical_vs_c"] = float(
                        (per[eng]["flags"] == per["c"]["flags"]).mean()
                    )
            for eng in per:
                per[eng].pop("flags")
            row = {"family": fam, "grid": g, "num_grasps": len(perts), "engines": per}
            rows.append(row)
            print(json.dumps(row), flush=True)
    record = {
        "name": "engine_agreement",
        "device": str(jax.devices()[0].device_kind),
        "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "rows": rows,
    }
    if out_dir:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "engine_agreement.json").write_text(json.dumps(record, indent=1))
    return record


def bench(opts) -> list[dict]:
    """The registered benchmark (benchmarks/suite.py): one record of `run`'s rows with the
    headline agreement, the least and the mean share of identical aligned flags."""
    impls = [i for i in (opts.impl or "jax").split(",") if i]
    tiny = opts.size == "tiny"
    res = run(impls, families=["flat"] if tiny else None, grids=["A"] if tiny else None)
    same = [
        e["identical_vs_c"]
        for r in res["rows"]
        for e in r["engines"].values()
        if "identical_vs_c" in e
    ]
    return [
        record(
            "engine_agreement",
            impls=",".join(impls),
            rows=res["rows"],
            num_grasps=sum(r["num_grasps"] for r in res["rows"]),
            min_identical_vs_c=min(same),
            mean_identical_vs_c=sum(same) / len(same),
        )
    ]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--impls", default="jax", help="MJX implementations, comma-separated")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    run([i for i in args.impls.split(",") if i], args.out)


if __name__ == "__main__":
    main()
