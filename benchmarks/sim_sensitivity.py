"""How much the solver caps and the grasp schedule change the outcome, on C MuJoCo (the oracle).

The default task's V-groove and flat finger over its 495-grasp grid plus 600 uniform draws;
each variant changes SimSpec fields (or, as `opt.NAME`, a compiled-model option) and reports the
aligned rate, the status counts and the share of grasps whose aligned flag and status equal the
first variant's (the default settings, or `ref`, a converged reference: half the time step and
uncapped solver). A setting that only saves time must leave them as unchanged as the default
settings are against `ref`, and as a sub-micron jitter of the start pose (`jitter`, the floor set
by the grasp's own sensitivity) leaves them.

Usage: python -m benchmarks.run -f sim_sensitivity [--variants base,it8,...] (a record per variant
in the benchmark history), or python -m benchmarks.sim_sensitivity [--variants ...] [--out FILE].
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import jax
import numpy as np

from benchmarks.common import apply_model_options, emit, record
from mjxgrip import config, geometry, grasp, scene

VARIANTS = {
    "base": {},
    "it8": {"iterations": 8},
    "it10": {"iterations": 10},
    "ls6": {"ls_iterations": 6},
    "hold0.1": {"hold_s": 0.1},
    "lift0.2": {"lift_s": 0.2},
    "approach0.04": {"approach_s": 0.04},
    "close0.2": {"close_s": 0.2},
    "ref": {"timestep_s": 0.001, "iterations": 50, "ls_iterations": 50},
    "jitter": {"jitter": 1e-7},
    "ls20": {"ls_iterations": 20},
    "pyramidal": {"cone": "pyramidal"},
    "cg": {"opt.solver": 1},
    "tc6": {"contact_timeconst_s": 0.006},
    "dt3": {"timestep_s": 0.003, "contact_timeconst_s": 0.006},
    "dt4": {"timestep_s": 0.004, "contact_timeconst_s": 0.008},
}


def compare(names) -> list[dict]:
    """One result per variant name (keys of VARIANTS), the first the reference."""
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variants {unknown}: choose from {', '.join(VARIANTS)}")
    results = []
    base = config.TaskSpec()
    grid, shape = grasp.grid_perturbations(base.perturb)
    uniform = np.array(grasp.sample_perturbations(jax.random.key(1), base.perturb, 600))
    perts = np.concatenate([grid, uniform]).astype(np.float32)
    centre = grasp.grid_centre(shape)
    ref = default = None
    for name in names:
        fields = {k: v for k, v in VARIANTS[name].items() if k != "jitter" and "." not in k}
        sim = dataclasses.replace(base.sim, **fields)
        task = dataclasses.replace(base, sim=sim)
        sc = scene.build_scene(task)
        apply_model_options(sc.model, VARIANTS[name])
        jitter = VARIANTS[name].get("jitter", 0.0)
        rng = np.random.default_rng(0)
        run_perts = perts + jitter * rng.standard_normal(perts.shape).astype(np.float32)
        ps = [
            geometry.FingerParams.from_spec(dataclasses.replace(task.finger, cutdepth_mm=c))
            for c in (task.finger.cutdepth_mm, 0.0)
        ]
        params = jax.tree_util.tree_map(lambda *x: np.stack(x), *ps)
        t0 = time.perf_counter()
        snaps = grasp.simulate_c(sc, task, params, run_perts)
        secs = time.perf_counter() - t0
        out = grasp.classify_host(sc, task, snaps, params.stroke, nominal=centre)
        aligned, status = np.asarray(out.aligned), np.asarray(out.status)
        rec = {
            "variant": name,
            "sim": VARIANTS[name],
            "grasps_per_design": int(perts.shape[0]),
            "designs": ["v", "flat"],
            "c_seconds": secs,
            "aligned_rate": aligned.mean(-1).tolist(),
            "status_counts": [np.bincount(s, minlength=len(grasp.Status)).tolist() for s in status],
        }
        if ref is None:
            ref = (aligned, status)
        else:
            rec["aligned_same"] = (aligned == ref[0]).mean(-1).tolist()
            rec["status_same"] = (status == ref[1]).mean(-1).tolist()
        if name == "base":
            default = (aligned, status)
        elif default is not None and ref is not default:
            rec["aligned_same_as_base"] = (aligned == default[0]).mean(-1).tolist()
            rec["status_same_as_base"] = (status == default[1]).mean(-1).tolist()
        results.append(rec)
    return results


def bench(opts) -> list[dict]:
    """The registered benchmark (benchmarks/suite.py): a record per variant."""
    return [record("sim_sensitivity", **r) for r in compare(opts.variants or list(VARIANTS))]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    for rec in compare(args.variants.split(",")):
        emit(rec, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
