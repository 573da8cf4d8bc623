"""Which rollouts set the constraint solver's iterations of a MuJoCo Warp batch.

MuJoCo Warp steps all worlds of a batch together and runs the solver until its slowest world has
converged (or reached `sim.iterations`), so every step of a batch costs the most iterations that
any of its worlds needs. This rolls out one candidate of a `mjxgrip run` folder's history (by
default the candidate with the highest simulation-failure rate) over the task's perturbation grid
on MJX-Warp (a GPU, or Warp's LLVM backend on the CPU), with every world's solver iterations at
every step, and reports the failure kinds (`grasp.sim_failure_kinds`) and the per-step maximum
over all worlds against the maximum over the worlds that do not fail.

Usage: python -m benchmarks.failure_iterations RUN_DIR [--generation G] [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import checkpoint_history, emit, record
from mjxgrip import config, grasp, scene, workflow


def main(argv=None) -> int:
    from mujoco import mjx

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a `mjxgrip run` output folder")
    ap.add_argument("--generation", type=int, default=None, help="default: the worst one's")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    report = json.loads((args.run / "report.json").read_text())
    task = config.apply_overrides(config.TaskSpec(), report["config"])
    task = dataclasses.replace(
        task, engine=dataclasses.replace(task.engine, engine="mjx", impl="warp")
    )
    hist = checkpoint_history(args.run)
    fail = hist[".aux['sim_failure_rate']"]  # (G, pop)
    g = int(np.argmax(fail.max(-1))) if args.generation is None else args.generation
    i = int(np.argmax(fail[g]))
    design = workflow.unit_to_design(jnp.asarray(hist[".unit_params"][g, i][None]), task)

    sc = scene.build_scene(task)
    mx = grasp.put_model(sc.model, "warp")
    perts, _ = grasp.grid_perturbations(task.perturb)
    bm, axes = scene.apply_designs_mjx(mx, sc, design.finger)
    fm, flat, _ = grasp.flatten_worlds(bm, axes, jnp.asarray(perts, jnp.float32))
    data = grasp.make_template_data(sc.model, "warp", flat.shape[0])
    ctrl = jnp.asarray(grasp.control_schedule(task))
    ends = jnp.asarray(grasp._phase_ends(task), jnp.int32)

    def one(m, qpos0):
        # simulate_mjx's rollout, with the solver iterations of every step
        def step(carry, xs):
            d, snaps = carry
            t, u = xs
            d = mjx.step(m, d.replace(ctrl=u))
            snaps = jnp.where((t == ends)[:, None], d.qpos[None], snaps)
            return (d, snaps), jnp.reshape(d._impl.solver_niter, ())

        snaps0 = jnp.zeros((3,) + qpos0.shape, qpos0.dtype)
        steps = jnp.arange(ctrl.shape[0], dtype=jnp.int32)
        (d, snaps), niter = jax.lax.scan(step, (data.replace(qpos=qpos0), snaps0), (steps, ctrl))
        return grasp.Snapshots(snaps[0], snaps[1], snaps[2], d.qvel, d.time), niter

    run = jax.jit(jax.vmap(one, in_axes=(axes, 0)))
    snaps, niter = run(fm, grasp.initial_qpos(sc, flat))
    snaps = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], snaps)  # (1, P, ...)
    niter = np.asarray(niter)  # (P, steps)
    out = grasp.classify_host(sc, task, snaps, np.asarray(design.finger.stroke), nominal=None)
    failed = np.asarray(out.status)[0] == grasp.Status.SIM_FAILURE
    kinds = {
        k: int(np.asarray(v)[0].sum()) for k, v in grasp.sim_failure_kinds(sc, task, snaps).items()
    }
    top_all = niter.max(0)
    top_ok = np.where(failed[:, None], 0, niter).max(0)
    emit(
        record(
            "failure_iterations",
            run=str(args.run),
            generation=g,
            candidate=i,
            sim_failure_rate_in_run=float(fail[g, i]),
            force_n=float(np.asarray(design.finger.force)[0]),
            grasps=int(perts.shape[0]),
            failed=int(failed.sum()),
            failure_kinds=kinds,
            max_iterations_per_step_mean=float(top_all.mean()),
            max_iterations_per_step_mean_without_failed=float(top_ok.mean()),
            steps_where_a_failed_world_sets_the_max=int((top_all > top_ok).sum()),
            steps_at_the_cap=int((top_all == task.sim.iterations).sum()),
            steps_at_the_cap_without_failed=int((top_ok == task.sim.iterations).sum()),
            steps=int(niter.shape[1]),
            iterations_per_world_step_mean=float(niter.mean()),
        ),
        args.out,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
