"""Where a run's simulation failures come from (C MuJoCo, the oracle).

Reads a `mjxgrip run` folder: `report.json` (the resolved task) and `checkpoint.npz` (every
candidate's unit parameters and metrics). Prints each candidate's grip force and
simulation-failure rate, then rolls out the two candidates with the most failures, and the same
two at the task's own grip force, over the task's perturbation grid at the default time step and
at two finer ones. Each gives the status counts and, for the failures, their kinds
(`grasp.sim_failure_kinds`: a C blow-up, the part still fast at the end of the hold, thrown, ...;
they overlap).

Usage: python -m benchmarks.sim_failures RUN_DIR [--out FILE]
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import checkpoint_history, emit, record, run_folder_args
from mjxgrip import grasp, scene, workflow

STEPS = {
    "default": {},
    "1ms": {"timestep_s": 0.001, "iterations": 50, "ls_iterations": 50},
    "0.5ms": {
        "timestep_s": 0.0005,
        "iterations": 50,
        "ls_iterations": 50,
        "contact_timeconst_s": 0.002,
    },
}


def _candidates(run: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Unit parameters (N, n) and metrics {name: (N,)} of every candidate of a run."""
    hist = checkpoint_history(run)
    unit = hist[".unit_params"].reshape(-1, hist[".unit_params"].shape[-1])
    aux = {
        n[len(".aux['") : -2]: v.reshape(unit.shape[0], *v.shape[2:])
        for n, v in hist.items()
        if n.startswith(".aux['")
    }
    return unit, aux


def main(argv=None) -> int:
    run, report, task, out_file = run_folder_args(argv)
    unit, aux = _candidates(run)
    force = np.asarray(workflow.unit_to_design(jnp.asarray(unit), task).finger.force)
    fail = aux["sim_failure_rate"]
    order = np.argsort(force)
    emit(
        record(
            "sim_failures_by_force",
            run=str(run),
            candidates=int(unit.shape[0]),
            force_n=force[order].round(1).tolist(),
            sim_failure_rate=fail[order].round(4).tolist(),
            alignment_rate=aux["alignment_rate"][order].round(4).tolist(),
        ),
        out_file,
    )
    worst = np.argsort(-fail)[:2]
    units = np.concatenate([unit[worst], unit[worst]])
    finger = workflow.unit_to_design(jnp.asarray(units), task).finger
    finger = finger._replace(
        force=finger.force.at[2:].set(jnp.float32(task.finger.force_n))
    )  # the same two at the task's own grip force
    finger = jax.tree_util.tree_map(np.asarray, finger)
    perts, shape = grasp.grid_perturbations(task.perturb)
    centre = grasp.grid_centre(shape)  # aligned against
    for name, fields in STEPS.items():
        t = dataclasses.replace(task, sim=dataclasses.replace(task.sim, **fields))
        sc = scene.build_scene(t)
        snaps = grasp.simulate_c(sc, t, finger, perts)
        out = grasp.classify_host(sc, t, snaps, finger.stroke, nominal=centre)
        status = np.asarray(out.status)
        emit(
            record(
                "sim_failures_time_step",
                steps=name,
                sim=fields,
                force_n=np.asarray(finger.force).tolist(),
                grasps=int(perts.shape[0]),
                status_counts=[
                    np.bincount(s, minlength=len(grasp.Status)).tolist() for s in status
                ],
                aligned=np.asarray(out.aligned).sum(-1).tolist(),
                failure_kinds={
                    k: (np.asarray(v) & (status == grasp.Status.SIM_FAILURE)).sum(-1).tolist()
                    for k, v in grasp.sim_failure_kinds(sc, t, snaps).items()
                },
            ),
            out_file,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
