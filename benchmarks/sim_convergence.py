"""Is a run's answer converged in the time step? The initial and final design, on C MuJoCo.

Reads a `mjxgrip run` folder: `report.json` (the resolved task, the initial and the final design)
and, if there, `vision_state.npz` (the run's vision table, so the errors are the run's). Rolls
out both designs over the task's perturbation grid plus the final evaluation's vision-drawn
grasps (generation 0's key: the grasps its `compensation_rate` counts) at the task's time step
and at two finer ones (uncapped solver), and reports per step the grid's alignment rate, the
compensation rate, the status counts, and the share of grasps whose aligned flag equals the
finest step's. The run's "can compensate?" answer holds only if the finer steps give the same
answer: a high-force finger at 2 ms can differ (see 2026-12-17_cpu_sim_failures.jsonl).

Usage: python -m benchmarks.sim_convergence RUN_DIR [--out FILE]
"""

from __future__ import annotations

import dataclasses
import math
import sys

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import emit, record, run_folder_args
from mjxgrip import api, cache, config, geometry, grasp, optimize, scene, vision

# the task's time step, then finer ones with an uncapped solver; the contact model
# (contact_timeconst_s) stays the task's, so only the discretization changes
STEPS = {
    "default": {},
    "1ms": {"timestep_s": 0.001, "iterations": 50, "ls_iterations": 50},
    "0.5ms": {"timestep_s": 0.0005, "iterations": 50, "ls_iterations": 50},
}


def _finger(task: config.TaskSpec, design: dict) -> geometry.FingerParams:
    """A report's design dict (FingerSpec keys, mm/deg/N) as batch-1 host FingerParams (SI)."""
    fields = {f.name for f in dataclasses.fields(task.finger)}
    spec = dataclasses.replace(task.finger, **{k: v for k, v in design.items() if k in fields})
    return jax.tree_util.tree_map(
        lambda x: np.asarray(x)[None], geometry.FingerParams.from_spec(spec)
    )


def main(argv=None) -> int:
    run, report, task, out_file = run_folder_args(argv)
    task = dataclasses.replace(task, engine=dataclasses.replace(task.engine, engine="c"))
    vtask = api.vision_key(task)
    own = cache.load_run_state(run / cache.RUN_FILE, vtask)
    if own is not None:
        api.pin_vision_state(vtask, own)
    ctx = api.task_context(task)
    key = optimize.generation_keys(jax.random.key(task.optimize.seed), 0)[1]
    num = task.align.num_compensation_grasps
    g = ctx.grid.shape[0]
    target = task.align.target_rate
    results = {}
    for which in ("initial", "final"):
        design = report[which]["design"]
        finger = _finger(task, design)
        step = jnp.float32(math.radians(design["theta_step_deg"]))
        vis = api.vision_perturbations(
            key, ctx.table, vision.errors_for_step(ctx.table, step), num
        )
        perts = np.concatenate([ctx.grid, np.asarray(vis)]).astype(np.float32)[None]
        flags = {}
        for name, fields in STEPS.items():
            t = dataclasses.replace(task, sim=dataclasses.replace(task.sim, **fields))
            sc = scene.build_scene(t)
            snaps = grasp.simulate_c(sc, t, finger, perts)
            out = jax.tree_util.tree_map(
                lambda x: np.asarray(x)[0],
                grasp.classify_host(sc, t, snaps, finger.stroke, nominal=ctx.centre),
            )
            flags[name] = out.aligned
            comp = float(out.aligned[g:].mean())
            results[(which, name)] = dict(
                design=which,
                steps=name,
                sim=fields,
                force_n=float(design["force_n"]),
                grid_alignment_rate=float(out.aligned[:g].mean()),
                compensation_rate=comp,
                can_compensate=comp >= target,
                status_counts=np.bincount(out.status, minlength=len(grasp.Status)).tolist(),
                report_compensation_rate=report[which]["metrics"]["compensation_rate"],
            )
        finest = flags[list(STEPS)[-1]]
        for name in STEPS:
            r = results[(which, name)]
            r["grid_flags_equal_finest"] = float((flags[name][:g] == finest[:g]).mean())
            r["draw_flags_equal_finest"] = float((flags[name][g:] == finest[g:]).mean())
            emit(record("sim_convergence", run=str(run), grasps=int(perts.shape[1]), **r), out_file)
    return 0


if __name__ == "__main__":
    sys.exit(main())
