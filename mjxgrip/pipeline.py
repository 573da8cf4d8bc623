"""`mjxgrip run`: the paper's Fig. 2 workflow end to end, as one pipeline of named stages.

    prepare -> search -> reselect -> finalize -> write      (composed by `run`)

1. `prepare`: check the task and the run folder (a resume's checkpoint), build the task's
   context (`api.prepare`: scene, vision table, grid, runtime model; a resume passes its stored
   vision state).
2. `search`: evaluate the initial finger and vision settings, answer "can compensate?" (does the
   finger align the grasps perturbed by that vision setting's errors at the target rate?), and
   if not optimize finger and vision parameters jointly with CMA-ES (checkpoint each
   generation); `write_optimization` writes optimization.json and the optimizer's plots.
3. `reselect`: pick the final design from the run's best candidates on fresh vision-error
   draws (`workflow.reselect`).
4. `finalize`: the final design's metrics on generation 0's draw; the answer pools the draws.
5. `write`: report.json (everything, including the resolved config), summary.txt,
   final_design.toml (the chosen design, loadable by align and run), finger.png and
   finger_optimized_mm.stl (`mjxgrip.export`, with the chosen design's grasp pictures),
   fig1_overlay.png, fig3_quantization.png (beside convergence.png, pareto.png,
   optimization.json and checkpoint.npz from `search`).

The overlap of host and device work (threads, compile-ahead, GC deferral) is `schedule`'s; the
stages call the libraries (api, optimize, workflow, figures), which run on the caller's thread.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future
from pathlib import Path
from typing import Any

import jax
import numpy as np
from tqdm.auto import tqdm

from mjxgrip import (
    api,
    cache,
    export,
    figures,
    files,
    grasp,
    optimize,
    parallel,
    schedule,
    vision,
)
from mjxgrip import workflow as wf
from mjxgrip._jax import to_host
from mjxgrip.config import InputError, TaskSpec, task_to_dict
from mjxgrip.optimize import GenerationRecord, Objective, OptState

__all__ = [
    "Prepared",
    "WorkflowResult",
    "finalize",
    "optimize_task",
    "prepare",
    "reselect",
    "run",
    "search",
    "write",
    "write_optimization",
]


@dataclasses.dataclass
class WorkflowResult:
    """Outcome of `search` (host arrays); `write_optimization` fills `pareto`, `paths`, `plots`.

    Attributes:
      best_unit: (n,) best design found, unit space.
      best_fitness: its fitness.
      state: final `OptState`.
      history: one `GenerationRecord` (NumPy arrays) per generation.
      initial: the initial design's evaluation `{"fitness": float, "aux": {...}}`.
      can_compensate: whether the initial design reaches the target rate (None when the
        objective reports no `compensation_rate`).
      pareto: the Pareto front entries (empty when aux lacks `runtime_s`/`compensation_rate`).
      paths: written files by role (`checkpoint`, `json`, `convergence_png`, `pareto_png`).
      resumed_from: generation the run resumed from, or None.
      plots: with `write_optimization(background=...)`, the future of the two PNG plots (its
        `result()` raises their error); the paths above name them already. Else None.
    """

    best_unit: np.ndarray
    best_fitness: float
    state: OptState
    history: list[GenerationRecord]
    initial: dict[str, Any]
    can_compensate: bool | None
    pareto: list[dict[str, Any]]
    paths: dict[str, str]
    resumed_from: int | None
    plots: Future | None = None
    # the run's identity in its checkpoint (`optimize.run_meta`), the parameter names, the
    # population, whether the optimization was skipped, this session's generation seconds
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)
    param_names: list[str] = dataclasses.field(default_factory=list)
    population: int = 0
    optimized: bool = True
    timing: list[float] = dataclasses.field(default_factory=list)


# ---------------------------------------------------------------------------------------------
# search: the initial evaluation and the CMA-ES generations


def search(
    task: TaskSpec,
    out_dir: str | Path,
    *,
    evaluate: Objective,
    x0: Any,
    param_names: Sequence[str] | None = None,
    resume: bool = False,
    progress: bool = True,
    optimize_if_compensates: bool = False,
    on_generation: Callable[[int, GenerationRecord], None] | None = None,
    mesh: Any = None,
    compile_ahead: Sequence[Callable[[], Any]] = (),
) -> WorkflowResult:
    """Evaluate the initial design and optimize with CMA-ES, checkpointing each generation.

    Writes `out_dir/checkpoint.npz` (state + history, atomically, every
    `task.optimize.checkpoint_every` generations and at the end).

    Args:
      task: the task; `task.optimize` gives the CMA-ES settings, `task.align.target_rate` the
        compensation target.
      out_dir: report folder (created).
      evaluate: the batched objective, `evaluate(key, unit_params (pop, n)) -> (fitness, aux)`.
      x0: (n,) initial design in unit space.
      param_names: n names for the JSON report (default `p0`, `p1`, ...).
      resume: continue from `out_dir/checkpoint.npz` if it exists (it must come from the same
        task and x0; the generation budget may differ). The result equals an uninterrupted run.
      progress: show a tqdm bar per generation.
      optimize_if_compensates: optimize even when the initial design already compensates (by
        default the paper's Fig. 2 stops there).
      on_generation: called as `on_generation(generation, record)` after each generation's
        checkpoint (host record).
      mesh: a `jax.sharding.Mesh` (`parallel.device_mesh`) to shard each generation's
        population over (`parallel.sharded_generation_step`), also across processes: every
        process then runs this function (SPMD), process 0 writes the checkpoint and the files,
        and every process resumes from the same checkpoint. None = one device.
      compile_ahead: the caller's programs for after the generations, as callables that
        trace them and return a `jax.stages.Lowered` (e.g. `lambda: jitted.lower(...)`).
        Where generations are due they run here, before anything is executed; the XLA
        compiles of what they return run in a background thread while the generations run.
        An exception in either is logged, not raised (the later call compiles again and
        raises).

    Every trace runs on this thread, before the first execution (`schedule`). The initial
    evaluation and the generation step are traced here, one after the other, and compiled side
    by side in two threads (one XLA compile keeps about one core busy).

    Raises:
      ValueError / ConfigError: bad x0 or a checkpoint from another run.
    """
    spec = task.optimize
    out = Path(out_dir)
    x0 = np.asarray(x0, np.float32)
    if x0.ndim != 1:
        raise ValueError(f"x0 must have shape (n,), got {x0.shape}")
    num_dims = x0.shape[0]
    names = list(param_names) if param_names is not None else [f"p{i}" for i in range(num_dims)]
    if len(names) != num_dims:
        raise ValueError(f"param_names has {len(names)} names for {num_dims} parameters")
    pop = optimize.population_size(spec, num_dims)
    out.mkdir(parents=True, exist_ok=True)
    target = task.align.target_rate
    ckpt = out / optimize.CHECKPOINT_FILE
    meta = optimize.run_meta(task, x0, names)

    key, eval_key0 = optimize.run_keys(spec.seed)
    state = optimize.init_state(key, x0, spec=spec)
    if mesh is None:
        step, evaluate_once = optimize.compiled(evaluate, spec)
        save, load, primary, host = (
            optimize.save_checkpoint,
            optimize.load_checkpoint,
            True,
            to_host,
        )
    else:
        step, evaluate_once = parallel.sharded_compiled(evaluate, spec, mesh)
        save = parallel.save_checkpoint_primary
        load = functools.partial(parallel.load_checkpoint_all, mesh=mesh)
        primary, host = parallel.is_primary(), to_host
    state_shape, record_shape = jax.eval_shape(step, key, state)

    history: list[GenerationRecord] = []
    resumed_from = None
    if resume and ckpt.exists():
        optimize.check_resumable(ckpt, meta)
        state, history, _ = load(ckpt, state_template=state_shape, record_template=record_shape)
        resumed_from = int(host(state.generation))

    start = int(host(state.generation))
    # Initial design, with generation 0's evaluation key (common random numbers with it).
    init_args = (eval_key0, jax.device_put(x0[None, :]))
    pool = schedule.pool(2, "mjxgrip-compile")
    init_ready = schedule.compile_ahead(pool, evaluate_once, init_args)
    due = start < spec.num_generations
    step_ready = schedule.compile_ahead(pool, step, (key, state)) if due else None
    lowered = [schedule.trace_ahead(fn) for fn in compile_ahead] if due else []
    try:
        if init_ready is not None:
            init_ready.result()
        init_fit, init_aux = evaluate_once(*init_args)
        init_aux = optimize.aux_dict(host(init_aux))
        initial = {
            "fitness": float(np.asarray(init_fit)[0]),
            "aux": {k: v[0] for k, v in init_aux.items()},
        }
        can_compensate = None
        if "compensation_rate" in init_aux:
            can_compensate = bool(init_aux["compensation_rate"][0] >= target)

        skip = can_compensate is True and not optimize_if_compensates
        stop = start if skip else max(start, spec.num_generations)
        during = []
        if stop > start:
            if step_ready is not None:
                step_ready.result()
            during = [pool.submit(low.compile) for low in lowered if low is not None]
        bar = tqdm(
            total=stop, initial=start, desc="CMA-ES", unit="gen", disable=not (progress and primary)
        )
        timing = []
        with bar:
            # One generation ahead: generation g + 1 is dispatched before generation g's record
            # is saved and reported, so the device runs on while the host does that.
            t0 = time.perf_counter()
            ahead = step(key, state) if stop > start else None
            for gen in range(start, stop):
                state, record = ahead
                record = host(record)
                ahead = step(key, state) if gen + 1 < stop else None
                now = time.perf_counter()
                timing.append(now - t0)
                t0 = now
                history.append(record)
                last = gen + 1 == stop
                if spec.checkpoint_every and ((gen + 1) % spec.checkpoint_every == 0 or last):
                    save(ckpt, state, history, meta=meta)
                bar.set_postfix(
                    best=f"{float(record.best_fitness):.4g}", sigma=f"{float(record.sigma):.3g}"
                )
                bar.update(1)
                if on_generation is not None:
                    on_generation(gen, record)
        for f in during:
            if (err := f.exception()) is not None:
                schedule.ahead_failed(err)
    finally:
        # an unused compile (the initial design compensated) finishes in the background
        pool.shutdown(wait=False, cancel_futures=True)

    state = host(state)
    best_unit = np.asarray(state.best_unit) if history else x0
    best_fitness = float(state.best_fitness) if history else initial["fitness"]
    if history and np.isfinite(initial["fitness"]) and not best_fitness <= initial["fitness"]:
        # the initial design is a candidate too: never report one worse than where we started
        best_unit, best_fitness = x0, initial["fitness"]
    return WorkflowResult(
        best_unit=best_unit,
        best_fitness=best_fitness,
        state=state,
        history=history,
        initial=initial,
        can_compensate=can_compensate,
        pareto=[],
        paths={"checkpoint": str(ckpt)},
        resumed_from=resumed_from,
        meta=meta,
        param_names=names,
        population=pop,
        optimized=not skip,
        timing=timing,
    )


def write_optimization(
    task: TaskSpec,
    out_dir: str | Path,
    res: WorkflowResult,
    *,
    primary: bool = True,
    background: Executor | None = None,
) -> WorkflowResult:
    """Write `optimization.json` (config, initial evaluation, per-generation summary, best
    design, Pareto front), `convergence.png`, and `pareto.png` when the objective's aux has
    `runtime_s` and `compensation_rate` (on the primary process); fills `res.pareto`,
    `res.paths` and `res.plots`.

    Args:
      background: an executor for the two plots (host work, about a second on an H100
        machine): they are rendered and written there while the caller goes on, and
        `res.plots` is their future. None: here, before returning.
    """
    out = Path(out_dir)
    history, target = res.history, task.align.target_rate
    pareto, points = optimize.pareto_entries(history, target)
    plots = {}
    if history and primary:
        plots[out / "convergence.png"] = functools.partial(
            figures.convergence_png, history, res.population
        )
        res.paths["convergence_png"] = str(out / "convergence.png")
    if points and primary:
        plots[out / "pareto.png"] = functools.partial(figures.pareto_png, points)
        res.paths["pareto_png"] = str(out / "pareto.png")
    if background is not None and plots:
        res.plots = background.submit(figures.write_pngs, plots)
    else:
        figures.write_pngs(plots)
    report = {
        "config": task_to_dict(task),
        "param_names": res.param_names,
        "x0_unit": np.asarray(res.meta["x0"], np.float32),
        "population": res.population,
        "initial": res.initial,
        "target_rate": target,
        "can_compensate_initially": res.can_compensate,
        "optimized": res.optimized,
        "resumed_from_generation": res.resumed_from,
        "num_evals": int(res.state.num_evals),
        "best": {"unit_params": res.best_unit, "fitness": res.best_fitness},
        "generations": [_generation_summary(r) for r in history],
        "pareto_front": pareto,
        "timing": {"generation_s_this_session": res.timing},
    }
    if primary:
        files.atomic_write(
            out / "optimization.json", json.dumps(optimize.jsonable(report), indent=1).encode()
        )
    res.paths["json"] = str(out / "optimization.json")
    res.pareto = pareto
    return res


def _generation_summary(r: GenerationRecord) -> dict[str, Any]:
    finite = np.any(np.isfinite(r.fitness))
    fit = np.where(np.isfinite(r.fitness), r.fitness, np.nan)
    return {
        "generation": int(r.generation),
        "best_fitness_so_far": float(r.best_fitness),
        "generation_best": float(np.nanmin(fit)) if finite else None,
        "generation_median": float(np.nanmedian(fit)) if finite else None,
        "num_failed": int(np.sum(~np.isfinite(r.fitness))),
        "sigma": float(r.sigma),
        "mean_unit": r.mean_unit,
    }


def optimize_task(
    task: TaskSpec,
    out_dir: str | Path,
    *,
    background: Executor | None = None,
    **kwargs: Any,
) -> WorkflowResult:
    """`search` then `write_optimization`: the optimizer's part of a run, on any objective
    (`evaluate`); keyword arguments as `search`'s."""
    res = search(task, out_dir, **kwargs)
    primary = kwargs.get("mesh") is None or parallel.is_primary()
    return write_optimization(task, out_dir, res, primary=primary, background=background)


# ---------------------------------------------------------------------------------------------
# The run's stages


@dataclasses.dataclass
class Prepared:
    """`prepare`'s result: what every later stage of a run reads."""

    task: TaskSpec  # after the CPU budget
    out: Path
    budget_msg: str | None
    init: api.Design  # the initial design (batch 1)
    x0: np.ndarray  # (n,) it in unit space
    names: list[str]
    ctx: api.TaskContext
    prep_s: float  # the context's seconds
    t_start: float  # perf_counter at the run's start
    t_ctx: float  # perf_counter before the context


def prepare(
    task: TaskSpec, out_dir: str | Path, *, resume: bool = False, preset_given: bool = True
) -> Prepared:
    """Check the task and the run folder, then build the task's context.

    Nothing is written into the run folder before a resume is known to be valid: its
    checkpoint exists and comes from this run, and its vision state is readable. A resumed run
    continues with the interrupted run's vision state (its runtime model is a measurement:
    measured again it would differ, and so would the result), passed to `api.prepare`.
    """
    t_start = time.perf_counter()
    out = Path(out_dir)
    task, budget_msg = wf.cpu_budget(task, preset_given=preset_given)
    api.check_perturb_mode(task, "mjxgrip run")
    init = api.initial_design(task)
    api.check_design(init, task)
    wf.space(task)  # the search ranges, before the long preparation
    x0 = wf.design_to_unit(init, task)
    names = [n for n, _, _ in wf.space(task)]
    vtask, run_state = api.vision_key(task), out / cache.RUN_FILE
    own = None
    if resume:
        ckpt = out / optimize.CHECKPOINT_FILE
        if not ckpt.is_file():
            raise InputError(
                f"--resume: {ckpt} does not exist, so there is nothing to resume in {str(out)!r}; "
                "run without --resume to start a fresh run there"
            )
        optimize.check_resumable(ckpt, optimize.run_meta(task, x0, names))
        own = cache.load_run_state(run_state, vtask, strict=True)
        if own is None:
            print(
                f"warning: {run_state} is missing: the resumed run computes its vision state "
                "again, so its result may differ from the uninterrupted run's",
                flush=True,
            )
    files.check_writable_dir(out, "the run folder (--out)")
    if budget_msg:
        print(budget_msg, flush=True)
    print(
        f"preparing the task (engine {api.engine_label(task)}: scene, vision table of "
        f"{task.align.num_vision_scenes} scenes, runtime model)...",
        flush=True,
    )
    t0 = time.perf_counter()
    ctx = api.prepare(task, own, submit=schedule.thread_submit("mjxgrip-vision"))
    prep_s = time.perf_counter() - t0
    if ctx.vision_source["source"] != "computed":
        print(
            f"vision table and runtime model from the {ctx.vision_source['source']}: "
            f"{ctx.vision_source['path']}",
            flush=True,
        )
    if own is None and jax.process_index() == 0:
        try:
            cache.save_run_state(run_state, vtask, ctx.table, ctx.runtime_model)
        except OSError as e:
            raise OSError(f"cannot write {run_state} (needed by --resume): {e}") from e
    return Prepared(task, out, budget_msg, init, x0, names, ctx, prep_s, t_start, t0)


def reselect(
    p: Prepared, res: WorkflowResult, evaluate_unit: Callable, mesh: Any
) -> dict[str, Any] | None:
    """The final design, picked from the run's best candidates on fresh vision-error draws
    (`workflow.reselect`); None without generations or draws."""
    task = p.task
    if res.history and task.optimize.reselect_draws:
        print(
            f"re-selecting the final design: the best {wf.reselect_size(task)} candidates on "
            f"{task.optimize.reselect_draws} fresh vision-error draws...",
            flush=True,
        )
    # Single device: all draws in one batch, without the grid (half the rollouts);
    # several: the already sharded evaluation, once per draw.
    draws = (
        wf.compiled_draws(p.ctx)
        if mesh is None
        else wf.draws_from_evaluate(evaluate_unit, batch=wf.population(task))
    )
    return wf.reselect(task, draws, res.history, p.x0)


def finalize(
    p: Prepared, res: WorkflowResult, chosen: dict[str, Any] | None, final_m: api.Metrics
) -> dict[str, Any]:
    """The decision: the initial and the final design's metrics and "can compensate?"; the
    final answer pools generation 0's draw with the re-selection draws."""
    task, target = p.task, p.task.align.target_rate
    best_unit = res.best_unit if chosen is None else chosen["unit"]
    best = wf.unit_to_design_host(np.asarray(best_unit)[None], task)
    init_design, final_design = wf.design_dict(p.init, task), wf.design_dict(best, task)
    init_m = api.Metrics(**{k: np.asarray(v)[None] for k, v in res.initial["aux"].items()})
    init_d, final_d = wf.metrics_dict(init_m), wf.metrics_dict(final_m)
    init_d["theta_step_deg"] = init_design["theta_step_deg"]
    final_d["theta_step_deg"] = final_design["theta_step_deg"]
    n_comp = task.align.num_compensation_grasps
    if chosen is None:
        final_rate, final_grasps = final_d["compensation_rate"], n_comp
    else:
        final_grasps = chosen["grasps"] + n_comp
        final_rate = (
            chosen["compensation_rate"] * chosen["grasps"] + final_d["compensation_rate"] * n_comp
        ) / final_grasps
        chosen = {k: v for k, v in chosen.items() if k != "unit"}
    return {
        "best": best,
        "init_design": init_design,
        "final_design": final_design,
        "init_d": init_d,
        "final_d": final_d,
        "can_init": init_d["compensation_rate"] >= target,
        "can_final": final_rate >= target,
        "final_rate": final_rate,
        "final_grasps": final_grasps,
        "chosen": chosen,
    }


def _summary(p: Prepared, res: WorkflowResult, d: dict[str, Any], sf: dict, wall: float) -> str:
    task, target = p.task, p.task.align.target_rate
    init_design, final_design = d["init_design"], d["final_design"]
    init_d, final_d, chosen = d["init_d"], d["final_d"], d["chosen"]
    n_comp = task.align.num_compensation_grasps
    lines = [
        "mjxgrip run: joint finger + vision design",
        f"task: part {task.part.kind}, finger cut {task.finger.cut}, target compensation "
        f"{target:.1%}, engine {api.engine_label(task)}",
        f"initial: step {init_design['theta_step_deg']:.2f} deg ({init_d['num_templates']:.0f} "
        f"templates, {init_d['runtime_ms']:.2f} ms), vision angle std "
        f"{init_d['vision_angle_std_deg']:.2f} deg, compensation {init_d['compensation_rate']:.1%}"
        f" -> can compensate: {'YES' if d['can_init'] else 'NO'}",
    ]
    if res.history:
        lines.append(
            f"optimized ({len(res.history)} generations x {wf.population(task)} designs x "
            f"{wf.num_grasps(task)} grasps): step {final_design['theta_step_deg']:.2f} deg "
            f"({final_d['num_templates']:.0f} templates, {final_d['runtime_ms']:.2f} ms), "
            f"compensation {d['final_rate']:.1%} on {d['final_grasps']} grasps -> can "
            f"compensate: {'YES' if d['can_final'] else 'NO'}; stress index "
            f"{final_d['stress_index']:.2f}, sane {bool(final_d['sane'])}"
        )
        lines.append(
            "optimized finger: "
            + ", ".join(
                f"{k}={final_design[k]:.4g}"
                for k in final_design
                if any(k.startswith(n) for n in task.optimize.finger_params)
            )
        )
    else:
        lines.append("the initial design already compensates: no optimization needed")
    note = (
        f"compensation rates are measured on grasps drawn from the vision errors, {n_comp} per "
        f"draw (one grasp = {1 / n_comp:.2%}); the initial design's on generation 0's draw"
    )
    if chosen is not None:
        note += (
            f"; the final design was picked from the run's best {chosen['candidates']} "
            f"candidates on {chosen['draws']} fresh draws, and its rate pools those draws with "
            f"generation 0's ({final_d['compensation_rate']:.1%} on generation 0's alone)"
        )
    lines.append(note)
    if sf["rollouts_failed"] or sf["initial_rate"] or sf["final_rate"]:
        lines.append(
            "simulation failures (blow-ups, or the part still moving fast at the end of the hold; "
            f"counted as failed grasps): initial {sf['initial_rate']:.2%}, final "
            f"{sf['final_rate']:.2%}, optimization {sf['rollouts_failed']} of {sf['rollouts']} "
            f"rollouts ({sf['rate']:.2%})"
        )
    if p.budget_msg:
        lines.append(p.budget_msg)
    src = p.ctx.vision_source["source"]
    lines.append(
        f"wall time {wall:.0f} s (task preparation {p.prep_s:.0f} s"
        f"{'; vision table and runtime model from the ' + src if src != 'computed' else ''})"
    )
    return "\n".join(lines)


def write(
    p: Prepared,
    res: WorkflowResult,
    d: dict[str, Any],
    fig_inputs: tuple | None,
    stage_s: dict[str, float],
    times: dict[str, float],
    *,
    primary: bool,
) -> dict[str, Any]:
    """The design files (`export.write_design_files`: final_design.toml, finger.png, the STL in
    mm and the chosen design's grasp pictures), Fig. 1, report.json and summary.txt (process 0
    writes the files); the report."""
    task, out, target = p.task, p.out, p.task.align.target_rate
    fig1 = fig3 = design_files = None
    if fig_inputs is not None:
        (vis, outcomes), fig3 = fig_inputs
        # final_design.toml, finger.png, the STL (mm), the chosen design's grasp pictures
        with schedule.timed(stage_s, "stl"):
            design_files = export.write_design_files(
                out,
                task,
                p.init.finger,
                d["best"].finger,
                d["final_design"]["theta_step_deg"],
                scene=p.ctx.scene,
                grasps=(vis, outcomes),
            )
        with schedule.timed(stage_s, "plots"):
            _, ys, ts = grasp.grid_axes(task.perturb)
            fig1 = figures.fig1(
                out / "fig1_overlay.png",
                (ys, ts),
                vis,
                np.asarray(outcomes.aligned),
                f"optimized: step {d['final_design']['theta_step_deg']:.2f} deg, compensation "
                f"{d['final_d']['compensation_rate']:.1%} (target {target:.0%})",
            )
    sf = wf.sim_failures(res.history, d["init_d"], d["final_d"], wf.num_grasps(task))
    wall = time.perf_counter() - p.t_start
    summary = _summary(p, res, d, sf, wall)
    ctx = p.ctx
    report = {
        "decision": {
            "can_compensate_initially": d["can_init"],
            "can_compensate_final": d["can_final"],
            "target_rate": target,
            "optimized": bool(res.history),
        },
        "initial": {"design": d["init_design"], "metrics": d["init_d"]},
        # metrics: on generation 0's draw, like the initial design's
        "final": {
            "design": d["final_design"],
            "metrics": d["final_d"],
            "compensation_rate_pooled": d["final_rate"],
            "compensation_grasps_pooled": d["final_grasps"],
            "reselection": d["chosen"],
        },
        "fig1": fig1,
        "fig3_quantization": fig3,
        "design_files": design_files,
        "optimization": {
            "json": res.paths.get("json"),
            "generations": len(res.history),
            "population": wf.population(task),
            "grasps_per_design": wf.num_grasps(task),
            "resumed_from": res.resumed_from,
            "pareto_front": res.pareto,
        },
        # simulation failures (grasp.Status.SIM_FAILURE): the initial and the final design's
        # rates and the optimization's rollouts
        "sim_failures": sf,
        "budget": p.budget_msg,
        # where the vision table and the runtime model came from (mjxgrip.cache)
        "vision_state": {
            **ctx.vision_source,
            "runtime_model": vision.runtime_model_to_dict(ctx.runtime_model),
        },
        "timing_s": {
            "wall": wall,
            "task_preparation": p.prep_s,
            # initial evaluation, every generation and the compiles (search)
            "optimization": times["opt"] - p.t_ctx - p.prep_s,
            "reselection": times["reselect"] - times["opt"],
            "final_evaluation": times["eval"] - times["reselect"],
            "figures_and_report": time.perf_counter() - times["eval"],
            # its parts: the STL export and Fig. 1's plot, after the final evaluation; Fig. 1's
            # data (C MuJoCo rollouts of the final design), Fig. 3's (the vision table's
            # statistics) and Fig. 3's plot, computed in threads beside the re-selection and the
            # final evaluation (their seconds overlap those stages)
            **{f"figures_{k}": v for k, v in stage_s.items()},
        },
        "config": task_to_dict(task),
        "summary_text": summary,
    }
    if primary:
        (out / "report.json").write_text(json.dumps(optimize.jsonable(report), indent=1))
        (out / "summary.txt").write_text(summary + "\n")
    return report


def _fig3_when_ready(
    out: Path, ctx: api.TaskContext, pending: Future, steps: list[tuple[str, float]]
) -> list[dict]:
    """Fig. 3 (`out/fig3_quantization.png`) once its rows (`pending`) are computed; the rows."""
    rows = pending.result()
    figures.run_fig3(out / "fig3_quantization.png", rows, ctx.runtime_model.label or "model", steps)
    return rows


# ---------------------------------------------------------------------------------------------
# The driver


def run(
    task: TaskSpec,
    out_dir: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    preset_given: bool = True,
    optimize_always: bool = False,
    on_generation: Callable[[int, Any], None] | None = None,
) -> dict[str, Any]:
    """Run the workflow (prepare -> search -> reselect -> finalize -> write); returns the
    report dict (also written to out_dir/report.json).

    Args:
      task: the task.
      out_dir: the report folder.
      resume: continue from out_dir/checkpoint.npz.
      progress: progress bars.
      preset_given: False when the user gave no config: then a CPU-only machine runs the CPU
        budget (`configs/cpu.toml`) and says so.
      optimize_always: optimize even if the initial design already compensates.
      on_generation: called after each generation as `on_generation(generation, record)`.

    With several devices (or processes, `parallel.initialize_distributed`) the population of
    each generation is sharded over them (`workflow.population_mesh`); every process runs this
    function and process 0 writes the files.

    Python's automatic garbage collection is deferred until the first generation's end (or the
    run's end, without generations): `schedule.gc_deferred`.
    """
    with schedule.gc_deferred() as started:

        def on_gen(gen: int, record: Any) -> None:
            started()
            if on_generation is not None:
                on_generation(gen, record)

        p = prepare(task, out_dir, resume=resume, preset_given=preset_given)
        return _run(
            p,
            resume=resume,
            progress=progress,
            optimize_always=optimize_always,
            on_generation=on_gen,
        )


def _run(
    p: Prepared,
    *,
    resume: bool,
    progress: bool,
    optimize_always: bool,
    on_generation: Callable[[int, Any], None],
) -> dict[str, Any]:
    task, out, ctx = p.task, p.out, p.ctx
    objective = wf.JointObjective(ctx)
    mesh = wf.population_mesh(task)
    if mesh is not None:
        print(f"sharding each generation over {mesh.devices.size} devices", flush=True)
    primary = jax.process_index() == 0
    # Host work for the report runs in threads while the device runs the re-selection and the
    # final evaluation: the convergence and Pareto plots, Fig. 3's table statistics from then
    # on and its plot once the final design is picked, Fig. 1's C MuJoCo rollouts of that
    # design. They get host copies and run nothing on the device (`schedule.figure_job`), nor
    # trace an MJX program (see `search`).
    figs = schedule.pool(2, "mjxgrip-figures") if primary else None
    stage_s: dict[str, float] = {}
    times: dict[str, float] = {}
    try:
        res = search(
            task,
            out,
            evaluate=objective,
            x0=p.x0,
            param_names=p.names,
            resume=resume,
            progress=progress,
            optimize_if_compensates=optimize_always,
            on_generation=on_generation,
            mesh=mesh,
            # the re-selection's batch, traced before and compiled while the generations run
            compile_ahead=[functools.partial(wf.lower_draws, ctx)]
            if mesh is None and task.optimize.reselect_draws
            else [],
        )
        res = write_optimization(task, out, res, primary=primary, background=figs)
        times["opt"] = time.perf_counter()
        # The optimizer's own jitted evaluation, compiled for one design by the initial
        # evaluation: the final metrics below (and the re-selection on several devices).
        if mesh is None:
            _, evaluate_unit = optimize.compiled(objective, task.optimize)
        else:
            _, evaluate_unit = parallel.sharded_compiled(objective, task.optimize, mesh)
        if figs:
            table, runtime_model = to_host((ctx.table, ctx.runtime_model))
            fig3_rows = figs.submit(
                schedule.figure_job, stage_s, "fig3", wf.fig3_rows, task, table, runtime_model
            )
        chosen = reselect(p, res, evaluate_unit, mesh)
        best_unit = res.best_unit if chosen is None else chosen["unit"]
        times["reselect"] = time.perf_counter()
        best = wf.unit_to_design_host(np.asarray(best_unit)[None], task)
        # The final design on generation 0's draw, the key of the initial evaluation
        # (search's, of the same unit-space design), whose metrics are the initial ones.
        eval_key = optimize.run_keys(task.optimize.seed)[1]
        if figs:
            host = to_host((best, eval_key))
            fig1_data = figs.submit(
                schedule.figure_job, stage_s, "fig1", wf.fig1_data, ctx, table, *host
            )
            steps = [
                ("initial", wf.design_dict(p.init, task)["theta_step_deg"]),
                ("optimized", wf.design_dict(best, task)["theta_step_deg"]),
            ]
            fig3_plot = figs.submit(
                schedule.figure_job,
                stage_s,
                "fig3_plot",
                _fig3_when_ready,
                out,
                ctx,
                fig3_rows,
                steps,
            )
        final_unit = jax.device_put(np.asarray(best_unit, np.float32)[None])
        final_m = api.Metrics(**to_host(evaluate_unit(eval_key, final_unit)[1]))
        times["eval"] = time.perf_counter()
        fig_inputs = (fig1_data.result(), fig3_plot.result()) if figs else None
        if res.plots is not None:
            res.plots.result()
    finally:
        if figs:
            figs.shutdown(wait=False, cancel_futures=True)
    d = finalize(p, res, chosen, final_m)
    return write(p, res, d, fig_inputs, stage_s, times, primary=primary)
