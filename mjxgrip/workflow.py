"""The library of `mjxgrip run` (the paper's Fig. 2 workflow; `mjxgrip.pipeline` drives it):
the search space, the joint objective, the re-selection and the report's data.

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

import functools
import math
import tomllib
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mjxgrip import api, geometry, grasp, optimize, parallel, vision
from mjxgrip._jax import host_jit, host_keys, to_host
from mjxgrip.config import ConfigError, TaskSpec, apply_overrides, builtin_config

__all__ = [
    "JointObjective",
    "compiled_draws",
    "cpu_budget",
    "design_to_unit",
    "lower_draws",
    "reselect",
    "space",
    "unit_to_design",
]


def space(task: TaskSpec) -> list[tuple[str, float, float]]:
    """The search space: (name, lo, hi) in SI units per optimized parameter, the rotation step
    last. Raises ConfigError if an `optimize.finger_ranges` entry leaves `PARAM_BOUNDS` or does
    not hold the task's finger (whose evaluation is the run's initial answer)."""
    opt = task.optimize
    ranges = opt.finger_ranges or [None] * len(opt.finger_params)
    space = []
    for i, (name, rng) in enumerate(zip(opt.finger_params, ranges, strict=True)):
        lo, hi = geometry.PARAM_BOUNDS[name]
        if rng is not None:
            key, factor, unit = geometry.SPEC_KEYS[name]
            tol = geometry.bound_slack(name)  # float32 rounding, as check_finger_params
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
    lo, hi = api.step_bounds(task)
    return space + [("theta_step", lo, hi)]


def unit_to_design(unit: jax.Array, task: TaskSpec) -> api.Design:
    """Map unit-cube parameters (pop, n) to a `Design` batch (pure jnp)."""
    dims = space(task)
    base = geometry.FingerParams.from_spec(task.finger)
    pop = unit.shape[0]
    vals = {n: lo + unit[:, i] * (hi - lo) for i, (n, lo, hi) in enumerate(dims)}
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
    for n, lo, hi in space(task):
        v = design.vision.theta_step_rad if n == "theta_step" else getattr(design.finger, n)
        out.append((float(np.asarray(v).reshape(-1)[0]) - lo) / (hi - lo))
    return np.clip(np.asarray(out, np.float32), 0.0, 1.0)


class JointObjective:
    """The CMA-ES objective for a task's context (`api.prepare`): unit params (pop, n) ->
    (joint objective, metrics).

    Hashable by its context (by identity), so the optimizer's compiled generation step is
    cached per context.
    """

    def __init__(self, ctx: api.TaskContext):
        self.ctx = ctx
        self.task = ctx.task

    def __hash__(self):
        return hash(("JointObjective", self.ctx))

    def __eq__(self, other):
        return isinstance(other, JointObjective) and other.ctx == self.ctx

    def __call__(self, key, unit):
        design = unit_to_design(unit, self.task)
        m = api.evaluate_batch(key, design, self.ctx)
        return m.objective, m._asdict()


def cpu_budget(task: TaskSpec, *, preset_given: bool) -> tuple[TaskSpec, str | None]:
    """On a machine without a GPU, size the default run to the CPU (the `cpu` preset)."""
    if api.resolve_engine(task) != "c" or preset_given:
        return task, None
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
    return optimize.population_size(task.optimize, len(space(task)))


def num_grasps(task: TaskSpec) -> int:
    return (
        int(np.prod([a[2] for a in (task.perturb.x_mm, task.perturb.y_mm, task.perturb.theta_deg)]))
        + task.align.num_compensation_grasps
    )


# fold_in tag of the re-selection draws' key: far above any generation index, so the draws
# are independent of every generation's
RESELECT_TAG = 0x5E1EC7


@functools.lru_cache(maxsize=8)
def compiled_draws(ctx: api.TaskContext) -> Callable[[jax.Array, jax.Array], dict[str, Any]]:
    """`api.compensation_draws` on unit-space candidates, jitted once per task context:
    `(keys (K,), unit (B, n)) -> {"compensation_rate": (B, K), "runtime_s", ...}`."""
    return jax.jit(
        lambda keys, unit: api.compensation_draws(keys, unit_to_design(unit, ctx.task), ctx)
    )


def reselect_size(task: TaskSpec) -> int:
    """The re-selection's batch: `optimize.reselect_candidates`, at most the population."""
    return min(task.optimize.reselect_candidates, population(task))


def lower_draws(ctx: api.TaskContext) -> jax.stages.Lowered:
    """`compiled_draws(ctx)` traced for the re-selection's shapes (`reselect`'s keys and its
    batch, `reselect_size`): the workflow traces it before the generations and compiles it in
    the background while they run, so that the re-selection's call runs without compiling."""
    task = ctx.task
    keys = jax.eval_shape(functools.partial(reselect_keys, 0, task.optimize.reselect_draws))
    unit = jax.ShapeDtypeStruct((reselect_size(task), len(space(task))), jnp.float32)
    return compiled_draws(ctx).lower(keys, unit)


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
        aux = [to_host(evaluate_unit(k, unit)[1]) for k in keys]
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


def reselect_keys(seed: int, draws: int) -> jax.Array:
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
        "stress_index", "sane": (B,)}` with B = `reselect_size(task)`: `compiled_draws(ctx)`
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
    keys = host_keys(reselect_keys, task.optimize.seed, draws)
    aux = to_host(evaluate_draws(keys, jax.device_put(batch)))
    per_draw = np.asarray(aux["compensation_rate"], np.float64)[:num]  # (num, draws)
    rates = list(per_draw.T)
    comp = per_draw.mean(-1)
    objective = np.asarray(
        joint_objective_host(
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
joint_objective_host = host_jit(optimize.joint_objective, static_argnames=("target_rate", "spec"))
unit_to_design_host = host_jit(unit_to_design, static_argnums=1)


def metrics_dict(m: api.Metrics, i: int = 0) -> dict[str, Any]:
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


def sim_failures(history, init_d: dict, final_d: dict, grasps: int) -> dict[str, Any]:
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


def design_dict(design: api.Design, task: TaskSpec) -> dict[str, Any]:
    f = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], design.finger)
    out = geometry.FingerParams(*[float(x) for x in f]).to_spec_dict()
    out["theta_step_deg"] = math.degrees(float(np.asarray(design.vision.theta_step_rad)[0]))
    out["cut"] = task.finger.cut
    return out


def plane_outcomes(ctx: api.TaskContext, design: api.Design, extra: np.ndarray) -> grasp.Outcomes:
    """Host-side outcomes of one design over the grid's plane through its centre along dx (the
    (ny * nt) grasps at the centre's dx, the plane Fig. 1 shows) plus `extra` perturbations.

    Rolled out on C MuJoCo (all cores) whatever the task's engine: one design's ~1k rollouts
    take seconds there, where an MJX engine would compile its rollouts for this shape
    again (tens of seconds). The engines agree on >= 95 % of aligned flags (tests/test_engines).
    The plane holds the grid's centre, the nominal grasp that `classify` measures the in-hand
    pose against, so every outcome equals that of a rollout of the whole grid.
    """
    task = ctx.task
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
    key = jax.random.wrap_key_data(key_data)
    return api.vision_perturbations(key, table, vision.errors_for_step(table, step), num)


_fig1_draw_host = host_jit(_fig1_draw, static_argnums=3)


def fig1_data(ctx: api.TaskContext, table: Any, design: api.Design, key_data: np.ndarray):
    """Fig. 1's data: `(vision-error perturbations (num, 3), the outcomes of the grid's plane at
    dx = 0 and of those grasps)` (`plane_outcomes`).

    `key_data` (`jax.random.key_data`) is the final evaluation's key, so the plotted grasps
    are the ones its compensation rate counts. Host in, host out: `table` (the task's vision
    table), `design` and `key_data` are NumPy copies, and the draw runs on the CPU device and
    the grasps on C MuJoCo (no MJX), so that `run` can call it in a thread beside the final
    evaluation (`schedule.figure_job`)."""
    step = np.asarray(design.vision.theta_step_rad, np.float32)[0]
    vis = _fig1_draw_host(key_data, table, step, ctx.task.align.num_compensation_grasps)
    return vis, plane_outcomes(ctx, design, vis)


def _fig3_stats(table: Any, runtime_model: Any, steps: jax.Array) -> tuple[Any, ...]:
    """The vision table's statistics, template counts and runtimes at each of `steps`."""
    errors, num, runtime = api.vision_side(table, runtime_model, steps)
    return jax.vmap(lambda e, s: api.vision_stats(table, e, s))(errors, steps), num, runtime


_fig3_stats_host = host_jit(_fig3_stats)


def fig3_rows(task: TaskSpec, table: Any, runtime_model: Any) -> list[dict]:
    """Fig. 3's rows from the vision table: angle-error std and runtime at 12 rotation steps.
    Independent of the design. Host in (NumPy copies of the task's vision table and runtime
    model), host out, JAX on the CPU device: `run` computes them in a thread during the
    re-selection (`schedule.figure_job`)."""
    lo, hi = api.step_bounds(task)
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
