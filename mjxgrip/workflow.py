"""`mjxgrip run`: the paper's Fig. 2 workflow end to end.

1. Evaluate the initial finger and vision settings (`evaluate_batch`).
2. Answer "can compensate?": does the finger align the grasps perturbed by that vision setting's
   errors at the task's target rate?
3. If not, optimize finger and vision parameters jointly with CMA-ES (`mjxgrip.optimize`): the
   lowest vision runtime whose error the fingers compensate, subject to manufacturability. The
   final design is picked from the run's best candidates on fresh vision-error draws
   (`reselect`), and "can compensate?" is answered for it on those draws and generation 0's.
4. Write a report folder: report.json (everything, including the resolved config),
   optimization.json + checkpoint.npz (resumable), final_design.toml (the chosen design, loadable
   by align and run), finger.png and finger_optimized_mm.stl (`mjxgrip.export`),
   fig1_overlay.png (vision error cloud on the alignment map), fig3_quantization.png,
   convergence.png, pareto.png and summary.txt.

The search space is the unit cube over `optimize.finger_params` (mapped linearly onto
`optimize.finger_ranges`, by default `geometry.PARAM_BOUNDS`) plus the rotation step (onto
[vision.table_step_deg, optimize.max_theta_step_deg]); the other finger parameters stay at the
task's values.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import json
import math
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mjxgrip import api, export, figures, geometry, grasp, optimize, parallel
from mjxgrip.config import (
    ConfigError,
    InputError,
    TaskSpec,
    apply_overrides,
    builtin_config,
    task_to_dict,
)

__all__ = ["unit_to_design", "design_to_unit", "JointObjective", "cpu_budget", "run"]


def _space(task: TaskSpec) -> list[tuple[str, float, float]]:
    """The search space: (name, lo, hi) in SI units per optimized parameter, the rotation step
    last. Raises ConfigError if an `optimize.finger_ranges` entry leaves `PARAM_BOUNDS` or does
    not hold the task's finger (whose evaluation is the run's initial answer)."""
    opt = task.optimize
    ranges = opt.finger_ranges or [None] * len(opt.finger_params)
    space = []
    for i, (name, rng) in enumerate(zip(opt.finger_params, ranges, strict=True)):
        lo, hi = geometry.PARAM_BOUNDS[name]
        if rng is not None:
            key, factor, unit = geometry._SPEC_KEYS[name]
            tol = geometry._bound_slack(name)  # float32 rounding, as check_finger_params
            if not (lo - tol <= rng[0] / factor and rng[1] / factor <= hi + tol):
                raise ConfigError(
                    f"optimize.finger_ranges[{i}] = [{rng[0]:g}, {rng[1]:g}] for {key} is out of "
                    f"range: allowed within [{lo * factor:g}, {hi * factor:g}] {unit}".rstrip()
                )
            value = float(getattr(task.finger, key)) / factor  # host-side: also under a trace
            lo, hi = max(lo, rng[0] / factor), min(hi, rng[1] / factor)
            if not (lo - tol <= value <= hi + tol):
                raise ConfigError(
                    f"finger.{key} = {value * factor:g} is outside its search range "
                    f"optimize.finger_ranges[{i}] = [{rng[0]:g}, {rng[1]:g}]: the task's finger "
                    "is the initial design and must lie inside"
                )
        space.append((name, lo, hi))
    lo, hi = api._step_bounds(task)
    return space + [("theta_step", lo, hi)]


def unit_to_design(unit: jax.Array, task: TaskSpec) -> api.Design:
    """Map unit-cube parameters (pop, n) to a `Design` batch (pure jnp)."""
    space = _space(task)
    base = geometry.FingerParams.from_spec(task.finger)
    pop = unit.shape[0]
    vals = {n: lo + unit[:, i] * (hi - lo) for i, (n, lo, hi) in enumerate(space)}
    finger = geometry.FingerParams(
        **{
            f: vals.get(f, jnp.full((pop,), getattr(base, f), jnp.float32)).astype(jnp.float32)
            for f in geometry.FingerParams._fields
        }
    )
    return api.Design(finger, api.VisionParams(vals["theta_step"].astype(jnp.float32)))


def design_to_unit(design: api.Design, task: TaskSpec) -> np.ndarray:
    """Inverse of `unit_to_design` for a batch-1 design (host), clipped into [0, 1]."""
    out = []
    for n, lo, hi in _space(task):
        v = design.vision.theta_step_rad if n == "theta_step" else getattr(design.finger, n)
        out.append((float(np.asarray(v).reshape(-1)[0]) - lo) / (hi - lo))
    return np.clip(np.asarray(out, np.float32), 0.0, 1.0)


class JointObjective:
    """The CMA-ES objective for a task: unit params (pop, n) -> (joint objective, metrics).

    Hashable by its task, so the optimizer's compiled generation step is cached per task.
    """

    def __init__(self, task: TaskSpec):
        self.task = task

    def __hash__(self):
        return hash(("JointObjective", self.task))

    def __eq__(self, other):
        return isinstance(other, JointObjective) and other.task == self.task

    def __call__(self, key, unit):
        design = unit_to_design(unit, self.task)
        m = api.evaluate_batch(key, design, task=self.task)
        return m.objective, m._asdict()


def cpu_budget(task: TaskSpec, *, preset_given: bool) -> tuple[TaskSpec, str | None]:
    """On a machine without a GPU, size the default run to the CPU (the `cpu` preset)."""
    if api.resolve_engine(task) != "c" or preset_given:
        return task, None
    import tomllib

    data = tomllib.loads(builtin_config("cpu").read_text())
    sized = apply_overrides(task, data)
    msg = (
        "no GPU found: running the CPU budget (configs/cpu.toml: "
        f"{sized.optimize.num_generations} generations x {population(sized)} designs x "
        f"{num_grasps(sized)} grasps on C MuJoCo, {sized.align.num_vision_scenes} vision scenes); "
        "pass a config (e.g. `mjxgrip run default`) for the full budget"
    )
    return sized, msg


def population_mesh(task: TaskSpec):
    """The device mesh to shard each generation's population over (`task.parallel.devices`),
    or None: one device, `devices = "single"`, or the C engine (its rollouts run on the host's
    cores, not on JAX devices)."""
    if api.resolve_engine(task) != "mjx" or task.parallel.devices == "single":
        return None
    mesh = parallel.device_mesh(task.parallel)
    return mesh if mesh.devices.size > 1 or jax.process_count() > 1 else None


def population(task: TaskSpec) -> int:
    return optimize.population_size(task.optimize, len(_space(task)))


def num_grasps(task: TaskSpec) -> int:
    return (
        int(np.prod([a[2] for a in (task.perturb.x_mm, task.perturb.y_mm, task.perturb.theta_deg)]))
        + task.align.num_compensation_grasps
    )


# fold_in tag of the re-selection draws' key: far above any generation index, so the draws
# are independent of every generation's
RESELECT_TAG = 0x5E1EC7


@functools.lru_cache(maxsize=8)
def compiled_draws(task: TaskSpec) -> Callable[[jax.Array, jax.Array], dict[str, Any]]:
    """`api.compensation_draws` on unit-space candidates, jitted once per task:
    `(keys (K,), unit (B, n)) -> {"compensation_rate": (B, K), "runtime_s", ...}`."""
    return jax.jit(
        lambda keys, unit: api.compensation_draws(keys, unit_to_design(unit, task), task=task)
    )


def reselect_size(task: TaskSpec) -> int:
    """The re-selection's batch: `optimize.reselect_candidates`, at most the population."""
    return min(task.optimize.reselect_candidates, population(task))


def lower_draws(task: TaskSpec) -> jax.stages.Lowered:
    """`compiled_draws(task)` traced for the re-selection's shapes (`reselect`'s keys and its
    batch, `reselect_size`): the workflow traces it before the generations and compiles it in
    the background while they run, so that the re-selection's call runs without compiling."""
    keys = jax.eval_shape(functools.partial(_reselect_keys, 0, task.optimize.reselect_draws))
    unit = jax.ShapeDtypeStruct((reselect_size(task), len(_space(task))), jnp.float32)
    return compiled_draws(task).lower(keys, unit)


def draws_from_evaluate(
    evaluate_unit: Callable[[jax.Array, jax.Array], Any], batch: int | None = None
) -> Callable[[jax.Array, jax.Array], dict[str, Any]]:
    """`compiled_draws`'s contract from a whole evaluation `(key, unit) -> (fitness, aux)`, one
    call per key (the multi-device path, whose evaluation is already sharded). `batch`: the
    evaluation's batch (its population); fewer designs are padded to it with copies of the
    first, whose results are dropped."""

    def draws(keys, unit):
        num = unit.shape[0]
        if batch is not None and num < batch:
            unit = jnp.concatenate([unit, jnp.repeat(unit[:1], batch - num, axis=0)])
        aux = [parallel.to_host(evaluate_unit(k, unit)[1]) for k in keys]
        out = {k: np.asarray(aux[0][k])[:num] for k in ("runtime_s", "stress_index", "sane")}
        out["compensation_rate"] = np.stack([a["compensation_rate"][:num] for a in aux], -1)
        return out

    return draws


def best_distinct(units: np.ndarray, fitness: np.ndarray, x0: np.ndarray, num: int) -> list[int]:
    """Indices of the `num` best candidates by fitness (non-finite last, ties in order), each
    design once and none equal to `x0`: the re-selection's candidates besides the initial design.

    Args:
      units: (N, n) every evaluated candidate in unit space (float32).
      fitness: (N,) their fitness.
      x0: (n,) the initial design in unit space.
      num: how many to pick at most.
    """
    order = np.argsort(np.where(np.isfinite(fitness), fitness, np.inf), kind="stable")
    picked, seen = [], {np.asarray(x0, np.float32).tobytes()}
    for i in order:
        if len(picked) == num:
            break
        if units[i].tobytes() not in seen:
            seen.add(units[i].tobytes())
            picked.append(int(i))
    return picked


def _reselect_keys(seed: int, draws: int) -> jax.Array:
    """The re-selection's `draws` keys, which no generation uses (`RESELECT_TAG`)."""
    return jax.random.split(jax.random.fold_in(jax.random.key(seed), RESELECT_TAG), draws)


def reselect(
    task: TaskSpec,
    evaluate_draws: Callable[[jax.Array, jax.Array], Any],
    history: list[optimize.GenerationRecord],
    x0: np.ndarray,
) -> dict[str, Any] | None:
    """Pick the final design on fresh vision-error draws.

    The optimizer's best-so-far is the best of every generation's noisy estimate, each on its
    own draw of `num_compensation_grasps` grasps, so it is biased: near the target it is
    typically a design that was lucky on its draw (on the default task on an H100: 99.05 % on
    its generation's draw, 98.87 % on generation 0's). Here the run's `reselect_size(task)` best
    distinct candidates by fitness (the initial design among them) are evaluated again, one
    batch on each of `task.optimize.reselect_draws` draws that no generation used, and the
    design with the lowest joint objective on the pooled compensation rate is the final one.

    Args:
      task: the task.
      evaluate_draws: `(keys (K,), unit (B, n)) -> {"compensation_rate": (B, K), "runtime_s",
        "stress_index", "sane": (B,)}` with B = `reselect_size(task)`: `compiled_draws(task)`
        (all draws in one batch, without the grid), or `draws_from_evaluate` of the optimizer's
        evaluation.
      history: the run's generation records.
      x0: (n,) the initial design in unit space.

    Returns:
      None without history or with `reselect_draws = 0`; else a dict with `unit` (n,), the
      chosen candidate's pooled `compensation_rate`, its per-draw rates, `objective`, `fitness`
      (on its generation's draw; None for the initial design), `generation` (-1: the initial
      design), the number of `candidates`, `draws` and `grasps` (per candidate, all draws).
    """
    draws = task.optimize.reselect_draws
    if not history or draws == 0:
        return None
    size = reselect_size(task)
    units = np.concatenate([np.asarray(r.unit_params, np.float32) for r in history])
    fit = np.concatenate([np.asarray(r.fitness, np.float64) for r in history])
    gens = np.concatenate([np.full(len(r.fitness), int(r.generation)) for r in history])
    picked = best_distinct(units, fit, x0, size - 1)
    cands = np.concatenate([np.asarray(x0, np.float32)[None], units[picked]])
    num = len(cands)
    # pad to the batch that `lower_draws` compiles for
    batch = np.concatenate([cands, np.repeat(cands[:1], size - num, axis=0)])
    keys = parallel.host_keys(_reselect_keys, task.optimize.seed, draws)
    aux = parallel.to_host(evaluate_draws(keys, jax.device_put(batch)))
    per_draw = np.asarray(aux["compensation_rate"], np.float64)[:num]  # (num, draws)
    rates = list(per_draw.T)
    comp = per_draw.mean(-1)
    objective = np.asarray(
        _joint_objective_host(
            np.asarray(aux["runtime_s"])[:num],
            comp.astype(np.float32),
            np.asarray(aux["stress_index"])[:num],
            np.asarray(aux["sane"])[:num],
            target_rate=task.align.target_rate,
            spec=task.optimize,
        ),
        np.float64,
    )
    best = int(np.argmin(objective))
    return {
        "unit": cands[best],
        "compensation_rate": float(comp[best]),
        "compensation_rate_per_draw": [float(r[best]) for r in rates],
        "objective": float(objective[best]),
        "fitness": float(fit[picked[best - 1]]) if best else None,
        "generation": int(gens[picked[best - 1]]) if best else -1,
        "candidates": num,
        "draws": draws,
        "grasps": draws * task.align.num_compensation_grasps,
    }


# Host-side versions of jnp code the workflow runs on host data once per run (run op by op on a
# GPU machine, each operation would compile on its own and move the data to the GPU)
_joint_objective_host = parallel.host_jit(
    optimize.joint_objective, static_argnames=("target_rate", "spec")
)
_unit_to_design_host = parallel.host_jit(unit_to_design, static_argnums=1)


def _metrics_dict(m: api.Metrics, i: int = 0) -> dict[str, Any]:
    d = {k: np.asarray(v)[i].tolist() for k, v in m._asdict().items()}
    box = d.pop("capability_box")
    d["capability_box"] = {
        "dx_mm": box[0] * 1e3,
        "dy_mm": box[1] * 1e3,
        "dtheta_deg": math.degrees(box[2]),
    }
    d["theta_step_deg"] = None
    d["vision_angle_std_deg"] = math.degrees(d["vision_angle_std_rad"])
    d["vision_pos_std_mm"] = d["vision_pos_std_m"] * 1e3
    d["runtime_ms"] = d["runtime_s"] * 1e3
    return d


def _sim_failures(history, init_d: dict, final_d: dict, grasps: int) -> dict[str, Any]:
    """Simulation failures: the initial and final design's rates and the optimization's count."""
    rates = [np.asarray(r.aux["sim_failure_rate"]) for r in history]
    failed = int(round(sum(float(r.sum()) for r in rates) * grasps))
    total = sum(r.size for r in rates) * grasps
    return {
        "initial_rate": init_d["sim_failure_rate"],
        "final_rate": final_d["sim_failure_rate"],
        "rollouts": total,
        "rollouts_failed": failed,
        "rate": failed / total if total else 0.0,
    }


def _design_dict(design: api.Design, task: TaskSpec) -> dict[str, Any]:
    f = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], design.finger)
    out = geometry.FingerParams(*[float(x) for x in f]).to_spec_dict()
    out["theta_step_deg"] = math.degrees(float(np.asarray(design.vision.theta_step_rad)[0]))
    out["cut"] = task.finger.cut
    return out


@contextlib.contextmanager
def _timed(seconds: dict[str, float], name: str):
    """Time the block into seconds[name]."""
    t = time.perf_counter()
    try:
        yield
    finally:
        seconds[name] = time.perf_counter() - t


def _figure_job(seconds: dict[str, float], name: str, fn: Callable[..., Any], *args) -> Any:
    """`fn(*args)` in a figure thread, timed into seconds[name], with JAX on the CPU device.

    The figure threads run beside the main thread's device programs, so they take host
    (NumPy) data only and run no program on the GPU: a program executed from a second thread
    while a MuJoCo Warp call captures its CUDA graph on the same stream breaks the capture (the
    default task's first run on an H100, 2026-12-21: Fig. 3's program beside the final
    evaluation, `CUDA_ERROR_STREAM_CAPTURE_UNSUPPORTED`, then a failed Warp allocation)."""
    with _timed(seconds, name), jax.default_device(parallel.host_device()):
        return fn(*args)


def _plane_outcomes(task: TaskSpec, design: api.Design, extra: np.ndarray) -> grasp.Outcomes:
    """Host-side outcomes of one design over the grid's plane through its centre along dx (the
    (ny * nt) grasps at the centre's dx, the plane Fig. 1 shows) plus `extra` perturbations.

    Rolled out on C MuJoCo (all cores) whatever the task's engine: one design's ~1k rollouts
    take seconds there, where an MJX engine would compile its rollouts for this shape
    again (tens of seconds). The engines agree on >= 95 % of aligned flags (tests/test_engines).
    The plane holds the grid's centre, the nominal grasp that `classify` measures the in-hand
    pose against, so every outcome equals that of a rollout of the whole grid.
    """
    ctx = api.task_context(task)
    nx, ny, nt = ctx.grid_shape
    plane = ctx.grid.reshape(nx, ny * nt, 3)[nx // 2]
    centre = ctx.centre - (nx // 2) * ny * nt
    perts = np.concatenate([plane, extra]).astype(np.float32)[None]
    finger = jax.tree_util.tree_map(np.asarray, design.finger)
    snaps = grasp.simulate_c(ctx.scene, task, finger, perts, num_threads=task.engine.num_threads)
    out = grasp.classify_host(ctx.scene, task, snaps, finger.stroke, nominal=centre)
    return jax.tree_util.tree_map(lambda x: x[0], out)


def _fig1_draw(key_data: jax.Array, table: Any, step: jax.Array, num: int) -> jax.Array:
    """The vision-error perturbations (num, 3) that the key `key_data` draws for `step`."""
    from mjxgrip import vision

    key = jax.random.wrap_key_data(key_data)
    return api._vision_perturbations(key, table, vision.errors_for_step(table, step), num)


_fig1_draw_host = parallel.host_jit(_fig1_draw, static_argnums=3)


def _fig1_data(task: TaskSpec, table: Any, design: api.Design, key_data: np.ndarray):
    """Fig. 1's data: `(vision-error perturbations (num, 3), the outcomes of the grid's plane at
    dx = 0 and of those grasps)` (`_plane_outcomes`).

    `key_data` (`jax.random.key_data`) is the final evaluation's key, so the plotted grasps
    are the ones its compensation rate counts. Host in, host out: `table` (the task's vision
    table), `design` and `key_data` are NumPy copies, and the draw runs on the CPU device and
    the grasps on C MuJoCo (no MJX), so that `run` can call it in a thread beside the final
    evaluation (`_figure_job`)."""
    step = np.asarray(design.vision.theta_step_rad, np.float32)[0]
    vis = _fig1_draw_host(key_data, table, step, task.align.num_compensation_grasps)
    return vis, _plane_outcomes(task, design, vis)


def _fig1(path: Path, task: TaskSpec, vis: np.ndarray, out: grasp.Outcomes, title: str) -> dict:
    """Fig. 1 style: the vision error cloud (as grasp perturbations, `_fig1_data`) on the
    alignment map at dx = 0 (`figures.fig1_figure`)."""
    _, ys, ts = grasp.grid_axes(task.perturb)
    g = len(ys) * len(ts)
    plane = out.aligned[:g].reshape(len(ys), len(ts))  # the plane at dx = 0
    fig, info = figures.fig1_figure(ys, ts, plane, vis, out.aligned[g:], title)
    fig.savefig(path, dpi=120)
    return info


def _fig3_stats(table: Any, runtime_model: Any, steps: jax.Array) -> tuple[Any, ...]:
    """The vision table's statistics, template counts and runtimes at each of `steps`."""
    errors, num, runtime = api._vision_side(table, runtime_model, steps)
    return jax.vmap(lambda e, s: api._vision_stats(table, e, s))(errors, steps), num, runtime


_fig3_stats_host = parallel.host_jit(_fig3_stats)


def _fig3_rows(task: TaskSpec, table: Any, runtime_model: Any) -> list[dict]:
    """Fig. 3's rows from the vision table: angle-error std and runtime at 12 rotation steps.
    Independent of the design. Host in (NumPy copies of the task's vision table and runtime
    model), host out, JAX on the CPU device: `run` computes them in a thread during the
    re-selection (`_figure_job`)."""
    lo, hi = api._step_bounds(task)
    steps = np.geomspace(max(lo, math.radians(0.5)), hi, 12).astype(np.float32)
    stats, num, runtime = _fig3_stats_host(table, runtime_model, steps)
    rows = [
        {
            "theta_step_deg": math.degrees(float(s)),
            "num_templates": int(n),
            "angle_std_deg": math.degrees(float(a)),
            "pos_std_mm": float(p) * 1e3,
            "gross_rate": float(g),
            "runtime_ms": float(r) * 1e3,
        }
        for s, n, a, p, g, r in zip(steps, num, stats[0], stats[1], stats[4], runtime, strict=True)
    ]
    return rows


def _fig3(path: Path, task: TaskSpec, rows: list[dict], chosen_deg: list[tuple[str, float]]):
    """The paper's Fig. 3 from `_fig3_rows` (`figures.fig3_figure`): runtime and angle-error std
    vs quantization, with the `(label, step in degrees)` designs marked."""
    ctx = api.task_context(task)
    fig = figures.fig3_figure(
        [r["theta_step_deg"] for r in rows],
        [(f"runtime ({ctx.runtime_model.label or 'model'})", [r["runtime_ms"] for r in rows])],
        [("angle error std", [r["angle_std_deg"] for r in rows])],
        title="vision: runtime and angle error against the rotation quantization",
        marks=chosen_deg,
        gross_rate=[r["gross_rate"] for r in rows],
    )
    fig.savefig(path, dpi=120)


def _fig3_when_ready(out: Path, task: TaskSpec, pending: Future, steps: list[tuple[str, float]]):
    """Fig. 3 (`out/fig3_quantization.png`) once its rows (`pending`) are computed; the rows."""
    rows = pending.result()
    _fig3(out / "fig3_quantization.png", task, rows, steps)
    return rows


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
    """Run the workflow; returns the report dict (also written to out_dir/report.json).

    Args:
      task: the task.
      out_dir: the report folder.
      resume: continue from out_dir/checkpoint.npz.
      progress: progress bars.
      preset_given: False when the user gave no config: then a CPU-only machine runs the CPU
        budget (`configs/cpu.toml`) and says so.
      optimize_always: optimize even if the initial design already compensates.
      on_generation: passed to `optimize.run_workflow` (called after each generation).

    With several devices (or processes, `parallel.initialize_distributed`) the population of
    each generation is sharded over them (`population_mesh`); every process runs this function
    and process 0 writes the files.

    Python's automatic garbage collection is deferred until the first generation's end (or the
    run's end, without generations): `_gc_deferred`.
    """
    with _gc_deferred() as started:

        def on_gen(gen: int, record: Any) -> None:
            started()
            if on_generation is not None:
                on_generation(gen, record)

        return _run(
            task,
            out_dir,
            resume=resume,
            progress=progress,
            preset_given=preset_given,
            optimize_always=optimize_always,
            on_generation=on_gen,
        )


@contextlib.contextmanager
def _gc_deferred():
    """Python's automatic garbage collection off until `started()` (yielded) or the block's end.

    A run's start builds long-lived objects and little garbage: it imports MuJoCo Warp, builds
    the scene and its model and traces three programs, about 0.8 million Python objects that
    survive, with about 11k objects of cyclic garbage on the default task (with 40 vision
    scenes). The collector would traverse the growing heap again and again meanwhile: on the
    2-core CPU, with MuJoCo Warp's CPU backend, the task context and the three traces took
    27-31 s, 6-8 s of it in collections (eight of them full; timed with `gc.callbacks`), and
    `from mujoco import mjx` alone took 8-12 s with collection on, 4.5-6 s with it off.
    `started()` freezes the objects alive then (`gc.freeze`: later collections skip them) and
    turns collection back on (if it was on); the block's end unfreezes them. Where frozen
    objects existed before (the caller's own `gc.freeze`), nothing is frozen or unfrozen here.
    """
    enabled, own = gc.isenabled(), gc.get_freeze_count() == 0
    state = {"deferred": True, "froze": False}

    def started() -> None:
        if state["deferred"]:
            state["deferred"] = False
            if own:
                gc.freeze()
                state["froze"] = True
            if enabled:
                gc.enable()

    gc.disable()
    try:
        yield started
    finally:
        started()
        if state["froze"]:
            gc.unfreeze()


def _run(
    task: TaskSpec,
    out_dir: str | Path,
    *,
    resume: bool,
    progress: bool,
    preset_given: bool,
    optimize_always: bool,
    on_generation: Callable[[int, Any], None],
) -> dict[str, Any]:
    t_start = time.perf_counter()
    out = Path(out_dir)
    task, budget_msg = cpu_budget(task, preset_given=preset_given)
    api.check_perturb_mode(task, "mjxgrip run")
    init = api.initial_design(task)
    api.check_design(init, task)
    _space(task)  # the search ranges, before the long preparation
    x0 = design_to_unit(init, task)
    names = [n for n, _, _ in _space(task)]
    # Nothing is written into the run folder before a resume is known to be valid: its
    # checkpoint exists and comes from this run, and its vision state is readable.
    from mjxgrip import cache, files

    vtask, run_state = api._vision_key(task), out / cache.RUN_FILE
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
    from mjxgrip.vision import runtime_model_to_dict

    t0 = time.perf_counter()
    # A resumed run continues with the interrupted run's vision state (its runtime model is a
    # measurement: measured again it would differ, and so would the result).
    if own is not None:
        api.pin_vision_state(vtask, own)
    ctx = api.task_context(task)
    prep_s = time.perf_counter() - t0
    if own is not None and not cache.same_state((ctx.table, ctx.runtime_model), own):
        print(
            f"warning: this process had evaluated the task before, so the resumed run uses "
            f"that vision state, not {run_state}'s; its result may differ from the "
            "uninterrupted run's",
            flush=True,
        )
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

    objective = JointObjective(task)
    mesh = population_mesh(task)
    if mesh is not None:
        print(f"sharding each generation over {mesh.devices.size} devices", flush=True)
    primary = jax.process_index() == 0
    # Host work for the report runs in threads while the device runs the re-selection and the
    # final evaluation: the convergence and Pareto plots, Fig. 3's table statistics from then
    # on and its plot once the final design is picked, Fig. 1's C MuJoCo rollouts of that
    # design. They get host copies and run nothing on the device (`_figure_job`), nor trace an
    # MJX program (see run_workflow).
    figs = ThreadPoolExecutor(2, thread_name_prefix="mjxgrip-figures") if primary else None
    stage_s: dict[str, float] = {}
    try:
        res = optimize.run_workflow(
            task,
            out,
            evaluate=objective,
            x0=x0,
            param_names=names,
            resume=resume,
            progress=progress,
            optimize_if_compensates=optimize_always,
            on_generation=on_generation,
            mesh=mesh,
            # the re-selection's batch, traced before and compiled while the generations run
            compile_ahead=[functools.partial(lower_draws, task)]
            if mesh is None and task.optimize.reselect_draws
            else [],
            background=figs,
        )
        t_opt = time.perf_counter()
        # The optimizer's own jitted evaluation, compiled for one design by the initial
        # evaluation: the final metrics below (and the re-selection on several devices).
        if mesh is None:
            _, evaluate_unit = optimize.compiled(objective, task.optimize)
        else:
            _, evaluate_unit = parallel.sharded_compiled(objective, task.optimize, mesh)
        if res.history and task.optimize.reselect_draws:
            print(
                f"re-selecting the final design: the best {reselect_size(task)} candidates on "
                f"{task.optimize.reselect_draws} fresh vision-error draws...",
                flush=True,
            )
        if figs:
            table, runtime_model = parallel.to_host((ctx.table, ctx.runtime_model))
            fig3_rows = figs.submit(
                _figure_job, stage_s, "fig3", _fig3_rows, task, table, runtime_model
            )
        # Single device: all draws in one batch, without the grid (half the rollouts);
        # several: the already sharded evaluation, once per draw.
        draws = (
            compiled_draws(task)
            if mesh is None
            else draws_from_evaluate(evaluate_unit, batch=population(task))
        )
        chosen = reselect(task, draws, res.history, x0)
        best_unit = res.best_unit if chosen is None else chosen["unit"]
        t_reselect = time.perf_counter()
        best = _unit_to_design_host(np.asarray(best_unit)[None], task)
        init_design, final_design = _design_dict(init, task), _design_dict(best, task)
        # The final design on generation 0's draw, the key of the initial evaluation
        # (run_workflow's, of the same unit-space design), whose metrics are the initial ones.
        eval_key = optimize.run_keys(task.optimize.seed)[1]
        if figs:
            host = parallel.to_host((best, eval_key))
            fig1_data = figs.submit(_figure_job, stage_s, "fig1", _fig1_data, task, table, *host)
            steps = [
                ("initial", init_design["theta_step_deg"]),
                ("optimized", final_design["theta_step_deg"]),
            ]
            fig3_plot = figs.submit(
                _figure_job, stage_s, "fig3_plot", _fig3_when_ready, out, task, fig3_rows, steps
            )
        final_unit = jax.device_put(np.asarray(best_unit, np.float32)[None])
        final_m = api.Metrics(**parallel.to_host(evaluate_unit(eval_key, final_unit)[1]))
        init_m = api.Metrics(**{k: np.asarray(v)[None] for k, v in res.initial["aux"].items()})
        t_eval = time.perf_counter()
        fig_inputs = (fig1_data.result(), fig3_plot.result()) if figs else None
        if res.plots is not None:
            res.plots.result()
    finally:
        if figs:
            figs.shutdown(wait=False, cancel_futures=True)
    target = task.align.target_rate
    init_d, final_d = _metrics_dict(init_m), _metrics_dict(final_m)
    init_d["theta_step_deg"] = init_design["theta_step_deg"]
    final_d["theta_step_deg"] = final_design["theta_step_deg"]
    can_init = init_d["compensation_rate"] >= target
    # The final answer pools generation 0's draw with the re-selection draws.
    n_comp = task.align.num_compensation_grasps
    if chosen is None:
        final_rate, final_grasps = final_d["compensation_rate"], n_comp
    else:
        final_grasps = chosen["grasps"] + n_comp
        final_rate = (
            chosen["compensation_rate"] * chosen["grasps"] + final_d["compensation_rate"] * n_comp
        ) / final_grasps
        chosen = {k: v for k, v in chosen.items() if k != "unit"}
    can_final = final_rate >= target

    fig1 = fig3 = design_files = None
    if fig_inputs is not None:  # process 0 writes the files
        (vis, outcomes), fig3 = fig_inputs
        # final_design.toml, finger.png, the STL (mm), the chosen design's grasp pictures
        with _timed(stage_s, "stl"):
            design_files = export.write_design_files(
                out,
                task,
                init.finger,
                best.finger,
                final_design["theta_step_deg"],
                scene=ctx.scene,
                grasps=(vis, outcomes),
            )
        with _timed(stage_s, "plots"):
            fig1 = _fig1(
                out / "fig1_overlay.png",
                task,
                vis,
                outcomes,
                f"optimized: step {final_design['theta_step_deg']:.2f} deg, compensation "
                f"{final_d['compensation_rate']:.1%} (target {target:.0%})",
            )
    lines = [
        "mjxgrip run: joint finger + vision design",
        f"task: part {task.part.kind}, finger cut {task.finger.cut}, target compensation "
        f"{target:.1%}, engine {api.engine_label(task)}",
        f"initial: step {init_design['theta_step_deg']:.2f} deg ({init_d['num_templates']:.0f} "
        f"templates, {init_d['runtime_ms']:.2f} ms), vision angle std "
        f"{init_d['vision_angle_std_deg']:.2f} deg, compensation {init_d['compensation_rate']:.1%}"
        f" -> can compensate: {'YES' if can_init else 'NO'}",
    ]
    if res.history:
        lines.append(
            f"optimized ({len(res.history)} generations x {population(task)} designs x "
            f"{num_grasps(task)} grasps): step {final_design['theta_step_deg']:.2f} deg "
            f"({final_d['num_templates']:.0f} templates, {final_d['runtime_ms']:.2f} ms), "
            f"compensation {final_rate:.1%} on {final_grasps} grasps -> can compensate: "
            f"{'YES' if can_final else 'NO'}; stress index {final_d['stress_index']:.2f}, "
            f"sane {bool(final_d['sane'])}"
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
    sf = _sim_failures(res.history, init_d, final_d, num_grasps(task))
    if sf["rollouts_failed"] or sf["initial_rate"] or sf["final_rate"]:
        lines.append(
            "simulation failures (blow-ups, or the part still moving fast at the end of the hold; "
            f"counted as failed grasps): initial {sf['initial_rate']:.2%}, final "
            f"{sf['final_rate']:.2%}, optimization {sf['rollouts_failed']} of {sf['rollouts']} "
            f"rollouts ({sf['rate']:.2%})"
        )
    if budget_msg:
        lines.append(budget_msg)
    wall = time.perf_counter() - t_start
    src = ctx.vision_source["source"]
    lines.append(
        f"wall time {wall:.0f} s (task preparation {prep_s:.0f} s"
        f"{'; vision table and runtime model from the ' + src if src != 'computed' else ''})"
    )
    summary = "\n".join(lines)
    report = {
        "decision": {
            "can_compensate_initially": can_init,
            "can_compensate_final": can_final,
            "target_rate": target,
            "optimized": bool(res.history),
        },
        "initial": {"design": init_design, "metrics": init_d},
        # metrics: on generation 0's draw, like the initial design's
        "final": {
            "design": final_design,
            "metrics": final_d,
            "compensation_rate_pooled": final_rate,
            "compensation_grasps_pooled": final_grasps,
            "reselection": chosen,
        },
        "fig1": fig1,
        "fig3_quantization": fig3,
        "design_files": design_files,
        "optimization": {
            "json": res.paths.get("json"),
            "generations": len(res.history),
            "population": population(task),
            "grasps_per_design": num_grasps(task),
            "resumed_from": res.resumed_from,
            "pareto_front": res.pareto,
        },
        # simulation failures (grasp.Status.SIM_FAILURE): the initial and the final design's
        # rates and the optimization's rollouts
        "sim_failures": sf,
        "budget": budget_msg,
        # where the vision table and the runtime model came from (mjxgrip.cache)
        "vision_state": {
            **ctx.vision_source,
            "runtime_model": runtime_model_to_dict(ctx.runtime_model),
        },
        "timing_s": {
            "wall": wall,
            "task_preparation": prep_s,
            # initial evaluation, every generation and the compiles (run_workflow)
            "optimization": t_opt - t0 - prep_s,
            "reselection": t_reselect - t_opt,
            "final_evaluation": t_eval - t_reselect,
            "figures_and_report": time.perf_counter() - t_eval,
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
        (out / "report.json").write_text(json.dumps(optimize._jsonable(report), indent=1))
        (out / "summary.txt").write_text(summary + "\n")
    return report
