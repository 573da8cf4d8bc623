"""Checks of a finished `mjxgrip run` folder: the library behind `mjxgrip check`.

Each reads the folder's `report.json` (the resolved task, the initial and final design) and its
`checkpoint.npz` (every generation's candidates and metrics), and returns JSON-able records
(dicts with a "name"):

  sim_failures   where the run's simulation failures come from: each candidate's grip force and
                 failure rate; the two worst candidates (and the same two at the task's own
                 force) on C MuJoCo at the task's time step and two finer ones, with the
                 failures' kinds (`grasp.sim_failure_kinds`).
  convergence    is the run's answer converged in the time step? The initial and final design
                 on C MuJoCo over the grid and the final evaluation's vision-drawn grasps, at the
                 task's step and two finer ones, against the finest.
  replay         evaluate the candidates of chosen generations of one or more runs again on this
                 machine: is a generation's time a function of its designs or of the machine?
  iterations     which rollouts set MuJoCo Warp's solver iterations of a batch (needs Warp).

The CLI imports this module inside `mjxgrip check` only, so `mjxgrip --help` stays fast.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mjxgrip import __version__, api, cache, config, geometry, grasp, optimize, scene, vision
from mjxgrip.config import InputError, TaskSpec, apply_overrides
from mjxgrip.workflow import JointObjective, best_distinct, design_to_unit, space, unit_to_design

REPORT_FILE = "report.json"
CHECKPOINT_FILE = optimize.CHECKPOINT_FILE

# the task's time step, then finer ones with an uncapped solver
SIM_FAILURE_STEPS = {
    "default": {},
    "1ms": {"timestep_s": 0.001, "iterations": 50, "ls_iterations": 50},
    "0.5ms": {
        "timestep_s": 0.0005,
        "iterations": 50,
        "ls_iterations": 50,
        "contact_timeconst_s": 0.002,
    },
}
# as above, but the contact model (contact_timeconst_s) stays the task's: only the
# discretization changes
CONVERGENCE_STEPS = {
    "default": {},
    "1ms": {"timestep_s": 0.001, "iterations": 50, "ls_iterations": 50},
    "0.5ms": {"timestep_s": 0.0005, "iterations": 50, "ls_iterations": 50},
}


def read_report(run_dir: str | Path) -> tuple[dict[str, Any], TaskSpec]:
    """A run folder's report.json and its resolved TaskSpec.

    Raises:
      InputError: no such folder, no report, or a report that is not JSON.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"run folder {run_dir} not found")
    path = run_dir / REPORT_FILE
    try:
        report = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path} not found: not the folder of a finished `mjxgrip run`") from None
    except ValueError as e:
        raise InputError(f"{path} is not JSON ({e})") from None
    return report, apply_overrides(TaskSpec(), report.get("config", {}))


def checkpoint_history(run_dir: str | Path) -> dict[str, np.ndarray]:
    """A run folder's checkpoint history: {leaf name: host array with a leading generation axis},
    e.g. ".unit_params" (G, pop, n), ".fitness" (G, pop), ".aux['sim_failure_rate']" (G, pop).

    Raises:
      InputError: the checkpoint is missing, unreadable or holds no history.
    """

    path = Path(run_dir) / CHECKPOINT_FILE
    arrays = cache.load_npz(path, "checkpoint")
    try:
        names = json.loads(str(arrays.pop("header")))["history_names"]
    except (KeyError, ValueError, TypeError) as e:
        raise InputError(f"checkpoint {path} has an unreadable header ({e})") from None
    if not names:
        raise InputError(f"checkpoint {path} holds no generation yet")
    return {n: arrays[f"history_{i:03d}"] for i, n in enumerate(names)}


def candidates(run_dir: str | Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Unit parameters (N, n) and metrics {name: (N,)} of every candidate of a run."""
    hist = checkpoint_history(run_dir)
    unit = hist[".unit_params"].reshape(-1, hist[".unit_params"].shape[-1])
    aux = {
        n[len(".aux['") : -2]: v.reshape(unit.shape[0], *v.shape[2:])
        for n, v in hist.items()
        if n.startswith(".aux['")
    }
    return unit, aux


def _record(name: str, run_dir, **fields) -> dict[str, Any]:

    return {
        "name": name,
        "run": str(run_dir),
        "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "mjxgrip": __version__,
        **fields,
    }


def sim_failures_by_force(run_dir: str | Path) -> dict[str, Any]:
    """Every candidate's grip force (N), simulation-failure and alignment rate, by force."""

    _, task = read_report(run_dir)
    unit, aux = candidates(run_dir)
    force = np.asarray(unit_to_design(jnp.asarray(unit), task).finger.force)
    order = np.argsort(force, kind="stable")
    return _record(
        "sim_failures_by_force",
        run_dir,
        candidates=int(unit.shape[0]),
        force_n=force[order].round(1).tolist(),
        sim_failure_rate=aux["sim_failure_rate"][order].round(4).tolist(),
        alignment_rate=aux["alignment_rate"][order].round(4).tolist(),
    )


def sim_failures(run_dir: str | Path, steps: dict[str, dict] | None = None) -> list[dict]:
    """`sim_failures_by_force`, then the two candidates with the most failures, and the same two
    at the task's own grip force, over the task's grid on C MuJoCo at each of `steps` (default
    SIM_FAILURE_STEPS): status counts, aligned counts and the failures' kinds (they overlap)."""

    _, task = read_report(run_dir)
    out = [sim_failures_by_force(run_dir)]
    unit, aux = candidates(run_dir)
    worst = np.argsort(-aux["sim_failure_rate"], kind="stable")[:2]
    finger = unit_to_design(jnp.asarray(np.concatenate([unit[worst], unit[worst]])), task).finger
    finger = finger._replace(force=finger.force.at[2:].set(jnp.float32(task.finger.force_n)))
    finger = jax.tree_util.tree_map(np.asarray, finger)
    perts, shape = grasp.grid_perturbations(task.perturb)
    centre = grasp.grid_centre(shape)  # aligned against
    for name, fields in (steps or SIM_FAILURE_STEPS).items():
        t = dataclasses.replace(task, sim=dataclasses.replace(task.sim, **fields))
        sc = scene.build_scene(t)
        snaps = grasp.simulate_c(sc, t, finger, perts)
        res = grasp.classify_host(sc, t, snaps, finger.stroke, nominal=centre)
        status = np.asarray(res.status)
        failed = status == grasp.Status.SIM_FAILURE
        out.append(
            _record(
                "sim_failures_time_step",
                run_dir,
                steps=name,
                sim=fields,
                force_n=np.asarray(finger.force).tolist(),
                grasps=int(perts.shape[0]),
                status_counts=[
                    np.bincount(s, minlength=len(grasp.Status)).tolist() for s in status
                ],
                aligned=np.asarray(res.aligned).sum(-1).tolist(),
                failure_kinds={
                    k: (np.asarray(v) & failed).sum(-1).tolist()
                    for k, v in grasp.sim_failure_kinds(sc, t, snaps).items()
                },
            )
        )
    return out


def _finger(task: TaskSpec, design: dict):
    """A report's design dict (FingerSpec keys, mm/deg/N) as batch-1 host FingerParams (SI)."""

    fields = {f.name for f in dataclasses.fields(task.finger)}
    spec = dataclasses.replace(task.finger, **{k: v for k, v in design.items() if k in fields})
    return jax.tree_util.tree_map(
        lambda x: np.asarray(x)[None], geometry.FingerParams.from_spec(spec)
    )


def convergence(run_dir: str | Path, steps: dict[str, dict] | None = None) -> list[dict]:
    """The run's initial and final design on C MuJoCo over the task's grid plus the final
    evaluation's vision-drawn grasps (generation 0's key: the grasps its compensation_rate
    counts), at each of `steps` (default CONVERGENCE_STEPS): grid alignment rate, compensation
    rate, "can compensate?", status counts, and the share of flags equal to the finest step's.
    With the run's `vision_state.npz` the vision errors are the run's own."""

    run_dir = Path(run_dir)
    report, task = read_report(run_dir)
    steps = steps or CONVERGENCE_STEPS
    task = dataclasses.replace(task, engine=dataclasses.replace(task.engine, engine="c"))
    # the run's own vision state where it has one (None: the task's, `api.prepare`)
    own = cache.load_run_state(run_dir / cache.RUN_FILE, api.vision_key(task))
    ctx = api.prepare(task, own)
    key = optimize.generation_keys(jax.random.key(task.optimize.seed), 0)[1]
    num = task.align.num_compensation_grasps
    g = ctx.grid.shape[0]
    out = []
    for which in ("initial", "final"):
        design = report[which]["design"]
        finger = _finger(task, design)
        step = jnp.float32(math.radians(design["theta_step_deg"]))
        vis = api.vision_perturbations(key, ctx.table, vision.errors_for_step(ctx.table, step), num)
        perts = np.concatenate([ctx.grid, np.asarray(vis)]).astype(np.float32)[None]
        flags, results = {}, {}
        for name, fields in steps.items():
            t = dataclasses.replace(task, sim=dataclasses.replace(task.sim, **fields))
            sc = scene.build_scene(t)
            snaps = grasp.simulate_c(sc, t, finger, perts)
            res = jax.tree_util.tree_map(
                lambda x: np.asarray(x)[0],
                grasp.classify_host(sc, t, snaps, finger.stroke, nominal=ctx.centre),
            )
            flags[name] = res.aligned
            comp = float(res.aligned[g:].mean())
            results[name] = dict(
                design=which,
                steps=name,
                sim=fields,
                force_n=float(design["force_n"]),
                grasps=int(perts.shape[1]),
                grid_alignment_rate=float(res.aligned[:g].mean()),
                compensation_rate=comp,
                can_compensate=comp >= task.align.target_rate,
                status_counts=np.bincount(res.status, minlength=len(grasp.Status)).tolist(),
                report_compensation_rate=report[which]["metrics"]["compensation_rate"],
            )
        finest = flags[list(steps)[-1]]
        for name, r in results.items():
            r["grid_flags_equal_finest"] = float((flags[name][:g] == finest[:g]).mean())
            r["draw_flags_equal_finest"] = float((flags[name][g:] == finest[g:]).mean())
            out.append(_record("sim_convergence", run_dir, **r))
    return out


def _design_dict(unit: np.ndarray, task: TaskSpec) -> dict[str, Any]:
    """The design of one candidate (unit parameters (n,)) as a report's design dict."""

    design = unit_to_design(jnp.asarray(unit)[None], task)
    f = [float(np.asarray(x)[0]) for x in design.finger]
    out = geometry.FingerParams(*f).to_spec_dict()
    out["theta_step_deg"] = math.degrees(float(np.asarray(design.vision.theta_step_rad)[0]))
    return out


def chosen_rank(run_dir: Path, units: np.ndarray, fitness: np.ndarray, x0, task) -> dict | None:
    """Where the run's re-selection choice stood among its candidates (the run's best distinct
    designs by fitness, `workflow.best_distinct`): 0 = the initial design, 1 = the optimizer's
    best-so-far; None where no candidate has the report's final design."""

    report, _ = read_report(run_dir)
    sel = report.get("final", {}).get("reselection")
    if not sel:
        return None
    out = {"candidates": sel["candidates"], "generation": sel["generation"]}
    if sel["generation"] < 0:
        return {"rank": 0, **out}
    final = report["final"]["design"]
    units = units.reshape(-1, units.shape[-1])
    fit = fitness.reshape(-1).astype(np.float64)
    for rank, i in enumerate(best_distinct(units, fit, x0, sel["candidates"] - 1), 1):
        d = _design_dict(units[i], task)
        if all(
            np.isclose(d[k], v, rtol=1e-5, atol=1e-6)
            for k, v in final.items()
            if isinstance(v, int | float) and k in d
        ):
            return {"rank": rank, **out}
    return {"rank": None, **out}


def replay(
    run_dirs: Sequence[str | Path],
    generations: Sequence[int] = (2, 5, 10, 15, 20, 25, 29),
    *,
    rounds: int = 2,
    preset: str | None = None,
) -> Iterator[dict]:
    """Evaluate the candidates of `generations` (0-based) of finished runs of one task (the
    default, or `preset`) again, with each generation's evaluation key (the same grasps), one
    population per call, the runs in turn within each generation and round so that all see the
    same machine. Yields, per run, the re-selection choice's rank (`chosen_rank`); the warm-up's
    seconds; then per evaluation the replay's seconds, the run's own interval for that
    generation and how many candidates got the same fitness (with the first run's vision
    state; GPU rollouts are not bit-reproducible).

    Raises:
      InputError: a run of another task, or the first run without its vision state.
    """

    cache.enable_compilation_cache()
    run_dirs = [Path(p) for p in run_dirs]
    task = config.load_task(preset, [])
    spec = task.optimize
    x0 = design_to_unit(api.initial_design(task), task)
    names = [n for n, _, _ in space(task)]  # the search space, as pipeline.prepare's
    meta = optimize.run_meta(task, x0, names)  # as a resumed run is checked
    hists = {}
    for p in run_dirs:
        read_report(p)
        if diff := optimize.checkpoint_differences(p / CHECKPOINT_FILE, meta):
            raise InputError(f"{p} is a run of another task (differs in {diff}): see --preset")
        hist = checkpoint_history(p)
        timing = json.loads((p / "optimization.json").read_text())["timing"]
        hists[p] = (hist[".unit_params"], hist[".fitness"], timing["generation_s_this_session"])
    # the first run's vision state: its runtime model is a measurement, part of the fitness
    vtask = api.vision_key(task)
    own = cache.load_run_state(run_dirs[0] / cache.RUN_FILE, vtask)
    if own is None:
        raise InputError(f"{run_dirs[0] / cache.RUN_FILE} is missing or of another task")
    _, evaluate = optimize.compiled(JointObjective(api.prepare(task, own)), spec)
    for p, (units, fitness, _) in hists.items():
        yield {
            "name": "replay_chosen",
            "run": str(p),
            "chosen": chosen_rank(p, units, fitness, x0, task),
        }
    first = hists[run_dirs[0]][0]
    t0 = time.perf_counter()  # the compile (or the persistent cache's load) and a first run
    jax.block_until_ready(evaluate(optimize.run_keys(spec.seed, 0)[1], jax.device_put(first[0])))
    yield {"name": "replay_warmup", "warmup_s": time.perf_counter() - t0}
    for rnd in range(rounds):
        for g in generations:
            k_eval = optimize.run_keys(spec.seed, g)[1]
            for p, (units, fitness, seconds) in hists.items():
                if g >= len(units):
                    continue
                t0 = time.perf_counter()
                fit, _ = evaluate(k_eval, jax.device_put(units[g]))
                fit = np.asarray(jax.block_until_ready(fit))
                sec = time.perf_counter() - t0
                # pipeline.optimize_task dispatches one generation ahead, and a dispatch
                # returns shortly before the device is done: the interval that ends after
                # generation g's dispatch, seconds[g - 1], is (mostly) generation g's device time
                own_s = float(seconds[g - 1]) if 2 <= g <= len(seconds) else None
                yield {
                    "name": "replay_generation",
                    "round": rnd,
                    "generation": g,
                    "run": str(p),
                    "replay_s": sec,
                    "run_interval_s": own_s,
                    "same_fitness": int(np.sum(np.isclose(fit, fitness[g], atol=1e-6))),
                    "population": int(fit.shape[0]),
                }


def failure_iterations(run_dir: str | Path, generation: int | None = None) -> dict[str, Any]:
    """Roll out one candidate of the run (default: the one with the highest simulation-failure
    rate, in the worst generation) over the task's grid on MJX-Warp (a GPU, or Warp's CPU
    backend), with every world's solver iterations at every step. MuJoCo Warp runs the solver
    until the slowest world of a batch has converged, so the record compares the per-step
    maximum over all worlds with that over the worlds that do not fail."""

    _, task = read_report(run_dir)
    task = dataclasses.replace(
        task, engine=dataclasses.replace(task.engine, engine="mjx", impl="warp")
    )
    hist = checkpoint_history(run_dir)
    fail = hist[".aux['sim_failure_rate']"]  # (G, pop)
    g = int(np.argmax(fail.max(-1))) if generation is None else generation
    if not 0 <= g < fail.shape[0]:
        raise InputError(f"--generation {g}: the run has generations 0 to {fail.shape[0] - 1}")
    i = int(np.argmax(fail[g]))
    design = unit_to_design(jnp.asarray(hist[".unit_params"][g, i][None]), task)

    sc = scene.build_scene(task)
    mx = grasp.put_model(sc.model, "warp")
    perts, _ = grasp.grid_perturbations(task.perturb)
    bm, axes = scene.apply_designs_mjx(mx, sc, design.finger)
    fm, flat, _ = grasp.flatten_worlds(bm, axes, jnp.asarray(perts, jnp.float32))
    data = grasp.make_template_data(sc.model, "warp", flat.shape[0])
    ctrl = jnp.asarray(grasp.control_schedule(task))
    ends = jnp.asarray(grasp.phase_ends(task), jnp.int32)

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
    res = grasp.classify_host(sc, task, snaps, np.asarray(design.finger.stroke), nominal=None)
    failed = np.asarray(res.status)[0] == grasp.Status.SIM_FAILURE
    kinds = {
        k: int(np.asarray(v)[0].sum()) for k, v in grasp.sim_failure_kinds(sc, task, snaps).items()
    }
    top_all = niter.max(0)
    top_ok = np.where(failed[:, None], 0, niter).max(0)
    return _record(
        "failure_iterations",
        run_dir,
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
    )
