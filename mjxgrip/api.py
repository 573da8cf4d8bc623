"""evaluate_batch and friends: one call from finger + vision designs to every metric.

`evaluate_batch(key, design, *, task)` is the public JAX entry point: pure, jit/vmap/scan-able,
one compile per task. It combines
- the grasp side: rollouts of every design over the task's perturbation grid (alignment
  capability box, success and alignment rates, variance alignment) and over grasp perturbations
  drawn from *that design's* vision error distribution (compensation rate);
- the vision side: matcher error statistics for the design's rotation step, read from a vision
  table scored once on a fine angle grid (static shapes for a continuous step), and the predicted
  runtime per pick from a runtime model;
- manufacturability: finger stress and volume indices and the sanity flag;
- the joint objective (`mjxgrip.optimize.joint_objective`).

Engines: with `engine = "mjx"` (the default on a GPU) rollouts run in-graph, in MuJoCo Warp where
warp-lang is installed (`engine.impl = "auto"`) or in MJX's JAX implementation. With `engine = "c"`
(the default on CPU, where MJX is 50-100x slower than C MuJoCo) they run in C MuJoCo on all cores
through `jax.pure_callback`: still callable under jit/vmap/scan, but the rollouts leave the graph.

Per-task state that is expensive and key-independent (scene, MJX model, vision table, runtime
model) is built once, on the host, by `ctx = prepare(task)`, and passed explicitly:
`evaluate_batch(key, design, ctx)`. `evaluate_batch(key, design, task=task)` still works: it
uses `task_context(task)`, a per-process memo of `prepare(task)` (kept for compatibility).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import logging
import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjxgrip import geometry, grasp, optimize, schedule, vision
from mjxgrip import scene as scene_lib
from mjxgrip.cache import load_vision_state, save_vision_state
from mjxgrip.config import ConfigError, OptimizeSpec, PartSpec, TaskSpec

log = logging.getLogger("mjxgrip")

__all__ = [
    "VisionParams",
    "Design",
    "Metrics",
    "TaskContext",
    "VisionState",
    "prepare",
    "task_context",
    "vision_key",
    "vision_state_for",
    "resolve_engine",
    "resolve_impl",
    "engine_label",
    "initial_design",
    "check_design",
    "check_task",
    "evaluate_batch",
]


class VisionParams(NamedTuple):
    """Vision parameters of a design (leading batch axis (D,))."""

    theta_step_rad: jax.Array  # template rotation quantization


class Design(NamedTuple):
    """A batch of joint designs: finger + vision parameters, each leaf with leading axis (D,)."""

    finger: geometry.FingerParams
    vision: VisionParams


class Metrics(NamedTuple):
    """evaluate_batch's output; every leaf has the leading batch axis (D,). SI units."""

    vision_angle_std_rad: jax.Array
    vision_pos_std_m: jax.Array  # mean of the x and y error std
    vision_angle_p99_rad: jax.Array  # 99th percentile of |angle error|
    vision_pos_p99_m: jax.Array  # 99th percentile of |position error|
    vision_gross_rate: jax.Array  # fraction of gross matcher failures
    num_templates: jax.Array
    runtime_s: jax.Array  # predicted vision runtime per pick
    capability_box: jax.Array  # (D, 3) half-widths [dx_m, dy_m, dtheta_rad]
    success_rate: jax.Array  # over the perturbation grid
    alignment_rate: jax.Array  # over the perturbation grid
    variance_alignment: jax.Array
    compensation_rate: jax.Array  # aligned fraction under this design's vision errors
    # fraction of all the design's rollouts (grid and compensation grasps) classified as
    # grasp.Status.SIM_FAILURE: blown up, or the part still moving fast (> 5 m/s or rad/s) or
    # far from the hand at the end of the hold; failed, unaligned grasps in the rates above
    sim_failure_rate: jax.Array
    stress_index: jax.Array
    volume_index: jax.Array
    sane: jax.Array  # bool
    objective: jax.Array  # joint objective, lower is better


@dataclasses.dataclass(frozen=True)
class TaskContext:
    """Key-independent, per-task state shared by every evaluate_batch call of that task."""

    task: TaskSpec
    engine: str
    impl: str  # MJX implementation ("jax" or "warp"); unused by the C engine
    scene: scene_lib.Scene
    mjx_model: Any
    grid: np.ndarray  # (G, 3) perturbation grid
    grid_shape: tuple[int, int, int]
    centre: int  # index of the nominal (unperturbed) grasp in the grid
    table: Any  # vision.VisionTable
    runtime_model: Any  # vision.RuntimeModel
    # where table and runtime_model came from: {"source": "computed" | "cache", "path", ...}
    vision_source: dict[str, Any]
    volume_limit_m3: float

    def __hash__(self):
        return id(self)

    def __eq__(self, other):
        return self is other


def resolve_engine(task: TaskSpec) -> str:
    """The rollout engine: the configured one, or for "auto" MJX on a GPU and C MuJoCo otherwise."""
    if task.engine.engine != "auto":
        return task.engine.engine
    return "mjx" if jax.default_backend() in ("gpu", "cuda", "rocm", "tpu") else "c"


def _has_warp() -> bool:
    return importlib.util.find_spec("warp") is not None


def resolve_impl(task: TaskSpec) -> str:
    """The MJX implementation: the configured one, or for "auto" Warp on a CUDA GPU with
    warp-lang installed and JAX otherwise. An explicit "warp" also runs on the CPU (Warp's LLVM
    backend): correct, for tests, but slower than the C engine.

    Raises:
      ConfigError: engine.impl = "warp" without warp-lang installed.
    """
    impl = task.engine.impl
    if impl == "auto":
        return "warp" if jax.default_backend() in ("gpu", "cuda") and _has_warp() else "jax"
    if impl == "warp" and resolve_engine(task) == "mjx" and not _has_warp():
        raise ConfigError(
            'engine.impl = "warp" needs warp-lang: pip install "mjxgrip[warp]" '
            '(or choose engine.impl = "jax" or "auto")'
        )
    return impl


def engine_label(task: TaskSpec) -> str:
    """What runs the rollouts, for reports: "mjx-warp", "mjx-jax" or "c-mujoco"."""
    return f"mjx-{resolve_impl(task)}" if resolve_engine(task) == "mjx" else "c-mujoco"


def _runtime_model(task: TaskSpec, *, bank=None, images=None):
    """Predicted matcher runtime per pick: from the task's coefficients if set, else measured now
    with `vision.runtime_backend` (OpenCV one image at a time on one CPU core, or the JAX matcher
    batched on the current device) at a few template counts.

    Args:
      task: the task.
      bank: a template bank on a finer angle grid (the vision table's): the timed banks are
        taken from it where their angles are on its grid (`vision.bank_for_step`), instead of
        rendered and compiled for each count.
      images: (S, H, W) scenes (the vision table's): the first `vision.runtime_images` are
        timed; None, or fewer: rendered here.
    """
    spec = task.vision
    al = task.align
    if al.runtime_per_template_s > 0:
        return vision.RuntimeModel(
            intercept_s=jnp.float32(al.runtime_intercept_s),
            per_template_s=jnp.float32(al.runtime_per_template_s),
            label="config",
        )
    # Four template counts; `measure_runtime` fits the line (non-negative intercept and slope).
    be = spec.runtime_backend
    n = spec.runtime_images
    if images is None or images.shape[0] < n:
        images, _ = vision.render_scene_set(jax.random.key(spec.seed + 1), task, n)
    rt = vision.measure_runtime(
        task,
        (20.0, 10.0, 5.0, 2.5),
        np.asarray(images[:n]),
        backends=(be,),
        repeats=3,
        num_threads=1,  # OpenCV: one image after another on one core (unused by JAX)
        # the bank comes to the host once; each timed bank is a subset of it
        banks=None
        if bank is None
        else functools.partial(vision.bank_for_step, jax.device_get(bank)),
    )
    fit = vision.runtime_model_from_dict(rt[f"{be}_model"])
    where = "1 CPU core" if be == "opencv" else rt["device"]
    return dataclasses.replace(fit, label=f"{fit.label} (measured, {where})")


def vision_key(task: TaskSpec) -> TaskSpec:
    """The part of a task that the vision table and runtime model depend on (not the finger, not
    the initial rotation step): tasks that differ elsewhere share them."""
    return TaskSpec(
        part=task.part,
        vision=dataclasses.replace(task.vision, theta_step_deg=1.0),
        align=dataclasses.replace(task.align, target_rate=0.5),
        optimize=OptimizeSpec(max_theta_step_deg=task.optimize.max_theta_step_deg),
    )


# (VisionTable, RuntimeModel, where they came from: {"source": "computed" | "cache" | ...})
VisionState = tuple[Any, Any, dict[str, Any]]
# `submit(fn, *args) -> Future`: runs `fn(*args)` beside the caller (`schedule.thread_submit`)
Submit = Callable[..., Any]


def vision_state_for(vtask: TaskSpec, *, submit: Submit | None = None) -> VisionState:
    """(VisionTable, RuntimeModel, where they came from) of a vision task (`vision_key(task)`):
    from the on-disk cache (`mjxgrip.cache`) when this machine has computed them before, else
    computed now (and cached).

    Args:
      vtask: the vision task.
      submit: runs the runtime model's timing beside the table's scoring on an accelerator (an
        OpenCV timing on one CPU core, the scoring on the device); None, or a CPU-only host
        (where the scoring's XLA work takes every core, so a timing beside it would measure
        the contention): one after the other.
    """
    t0 = time.perf_counter()
    cached = load_vision_state(vtask)
    if cached is not None:
        log.info(
            "vision table and runtime model loaded from %s (written %s) in %.1f s",
            cached[2]["path"],
            cached[2]["written"],
            time.perf_counter() - t0,
        )
        return cached
    seconds = {}

    def timed(name, fn):
        t = time.perf_counter()
        out = fn()
        seconds[name] = time.perf_counter() - t
        return out

    # The table's templates and scenes (rendered side by side), then its scores. The runtime
    # model times banks taken from the table's templates, on its first scenes.
    grid, bank, images, truth = timed(
        "inputs",
        lambda: vision.table_inputs(
            jax.random.key(vtask.vision.seed),
            vtask,
            num_scenes=vtask.align.num_vision_scenes,
            max_step_deg=vtask.optimize.max_theta_step_deg,
        ),
    )
    beside = submit is not None and jax.default_backend() != "cpu"

    def model_fn():
        return _runtime_model(vtask, bank=bank, images=images)

    model_future = submit(timed, "model", model_fn) if beside else None
    table = timed(
        "scores",
        lambda: jax.block_until_ready(vision.table_from_inputs(vtask, grid, bank, images, truth)),
    )
    model = model_future.result() if beside else timed("model", model_fn)
    log.info(
        "vision table (%d scenes x %d angles): templates and scenes %.1f s, scores %.1f s; "
        "runtime model %.1f s (%s); %.1f s in all",
        table.scores.shape[0],
        table.scores.shape[1],
        seconds["inputs"],
        seconds["scores"],
        seconds["model"],
        "beside the scores" if beside else "after them",
        time.perf_counter() - t0,
    )
    return table, model, save_vision_state(vtask, table, model)


def prepare(
    task: TaskSpec, vision_state: VisionState | None = None, *, submit: Submit | None = None
) -> TaskContext:
    """All host work of a task, once: the scene, MJX model, perturbation grid, vision table and
    runtime model. Pass the result to `evaluate_batch(key, design, ctx)`.

    Args:
      task: the task.
      vision_state: the task's (VisionTable, RuntimeModel, info) to use (`mjxgrip run --resume`
        passes the interrupted run's); None: `vision_state_for(vision_key(task))`.
      submit: runs the vision state beside the scene's compile and its model's transfer to the
        device (MuJoCo Warp's set-up, seconds on a GPU), and the runtime timing beside the
        table's scores (`vision_state_for`); None: one after the other, on this thread.

    Raises:
      ConfigError: a task no grasp can succeed in (`check_task`), an unsupported perturb mode.
    """
    check_perturb_mode(task)
    grasp.check_grid_centred(task.perturb)
    part = task_part(task.part)
    check_task(task, part)
    engine, impl = resolve_engine(task), resolve_impl(task)
    vtask = vision_key(task)
    pending = None
    if vision_state is None and submit is not None:
        pending = submit(functools.partial(vision_state_for, submit=submit), vtask)
    sc = scene_lib.build_scene(task, part)
    mx = None
    if engine == "mjx":
        mx = grasp.put_model(sc.model, impl)
    grid, shape = grasp.grid_perturbations(task.perturb)
    centre = grasp.grid_centre(shape)
    if vision_state is None:
        vision_state = pending.result() if pending is not None else vision_state_for(vtask)
    table, runtime_model, vision_source = vision_state
    p0 = geometry.FingerParams.from_spec(task.finger)
    blank = float(p0.length * p0.width * p0.depth)
    return TaskContext(
        task=task,
        engine=engine,
        impl=impl,
        scene=sc,
        mjx_model=mx,
        grid=grid,
        grid_shape=shape,
        centre=centre,
        table=table,
        runtime_model=runtime_model,
        vision_source=vision_source,
        volume_limit_m3=2.0 * blank,
    )


def task_context(task: TaskSpec) -> TaskContext:
    """`prepare(task)`, memoized per task in this process: the compatibility path of
    `evaluate_batch(key, design, task=task)`. Safe to call inside a jit trace: the preparation
    runs on a thread of its own (`schedule.in_thread`), outside the caller's trace, so its
    host-side JAX work is not staged into the caller's graph. New code calls `prepare` once,
    outside any trace, and passes the context."""
    return schedule.in_thread(_memo_context, task, name="mjxgrip-context").result()


@functools.lru_cache(maxsize=8)
def _memo_context(task: TaskSpec) -> TaskContext:
    return prepare(task)


def check_perturb_mode(task: TaskSpec, where: str = "evaluate_batch") -> None:
    """Refuse `perturb.mode = "uniform"`: `mjxgrip align`, `mjxgrip run` and `evaluate_batch`
    roll out the regular grid (perturb.x_mm, y_mm, theta_deg) only, and would otherwise ignore
    the mode while reporting it (`grasp.sample_perturbations` draws the uniform samples for a
    caller's own rollouts).

    Raises:
      ConfigError naming perturb.mode and `where`.
    """
    if task.perturb.mode != "grid":
        raise ConfigError(
            f"perturb.mode = {task.perturb.mode!r} is not supported by {where}, which rolls out "
            "the grid perturb.x_mm, y_mm, theta_deg: set perturb.mode = 'grid'"
        )


def initial_design(task: TaskSpec) -> Design:
    """The task's initial design (finger from `task.finger`, step from `task.vision`), batch 1."""
    f = geometry.FingerParams.from_spec(task.finger)
    f = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32)[None], f)
    v = VisionParams(np.full((1,), math.radians(task.vision.theta_step_deg), np.float32))
    # built on the host and transferred as one tree: no eager device operation to compile
    return jax.device_put(Design(f, v))


def check_design(design: Design, task: TaskSpec) -> None:
    """Host-side validation of a design batch: structure, shapes, NaN, bounds, sanity.

    Raises:
      TypeError: not a Design, or a leaf that is not a real NumPy/JAX array (a list, str,
        Python scalar, bool or complex array).
      ValueError naming the field (and batch index) with the allowed range; an empty batch.
    """
    if not isinstance(design, Design):
        raise TypeError(f"design must be an mjxgrip.Design, got {type(design).__name__}")
    leaves = {f"finger.{k}": v for k, v in design.finger._asdict().items()}
    leaves["vision.theta_step_rad"] = design.vision.theta_step_rad
    for k, v in leaves.items():
        # arrays only: a list, str or Python scalar would be converted (or rejected) somewhere
        # inside evaluate_batch; bool and complex arrays would be cast silently
        if not isinstance(v, np.ndarray | jax.Array):
            raise TypeError(
                f"design.{k} is a {type(v).__name__}: give a float32 array of shape (D,) "
                "(NumPy or JAX)"
            )
        if np.dtype(v.dtype).kind not in "fiu":
            raise TypeError(
                f"design.{k} has dtype {v.dtype}: give a real (float32) array of shape (D,)"
            )
    shapes = {k: np.shape(v) for k, v in leaves.items()}
    first = next(iter(shapes.values()))
    if len(first) != 1:
        raise ValueError(f"design leaves need one leading batch axis (D,), got shape {first}")
    if first[0] == 0:
        raise ValueError("design batch is empty (D = 0): give at least one design")
    for k, s in shapes.items():
        if s != first:
            raise ValueError(f"design.{k} has shape {s}, expected {first} like the other fields")
    step = np.asarray(design.vision.theta_step_rad, np.float64)
    lo, hi = step_bounds(task)
    if task.vision.theta_step_deg > task.optimize.max_theta_step_deg:
        raise ValueError(
            f"vision.theta_step_deg = {task.vision.theta_step_deg} exceeds "
            f"optimize.max_theta_step_deg = {task.optimize.max_theta_step_deg}"
        )
    bad = ~np.isfinite(step) | (step < lo - 1e-9) | (step > hi + 1e-9)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(
            f"design.vision.theta_step_rad[{i}] = {step[i]!r} is out of range: allowed "
            f"[{lo:.6g}, {hi:.6g}] rad ({math.degrees(lo):g}..{math.degrees(hi):g} deg)"
        )
    geometry.check_finger_params(jax.tree_util.tree_map(np.asarray, design.finger), task.finger.cut)
    check_task(task)
    opening_mm = 1e3 * (
        np.asarray(design.finger.jawdist, np.float64) + np.asarray(design.finger.stroke, np.float64)
    )
    for i, mm in enumerate(opening_mm):
        _jaws_clear(task, task_part(task.part), float(mm), f"design.finger.stroke[{i}]")


@functools.lru_cache(maxsize=4)
def task_part(spec: PartSpec) -> geometry.Part:
    """`geometry.load_part(spec)`, loaded once per part spec (the checks and the scene share it)."""
    return geometry.load_part(spec)


def _jaws_clear(task: TaskSpec, part: geometry.Part, opening_mm: float, where: str) -> None:
    """The open jaws (`opening_mm` = jawdist + stroke) must be wider than the part along the
    closing axis (x in the part frame), or no grasp can start."""
    extent_mm = float(part.mesh.extents[0]) * 1e3
    if opening_mm > extent_mm:
        return
    hint = ""
    if task.part.kind == "mesh":
        raw = extent_mm / 1e3 / geometry.PART_UNIT_SCALES[task.part.units]
        lo = geometry.PART_SIZE_RANGE_M[0]
        fits = [
            (u, raw * k * 1e3)
            for u, k in geometry.PART_UNIT_SCALES.items()
            if u != task.part.units and lo <= raw * k and raw * k * 1e3 < opening_mm
        ]
        if fits:
            hint = (
                f" (read with part.units = {fits[0][0]!r} the part would be "
                f"{fits[0][1]:.4g} mm long: check part.units)"
            )
    raise ConfigError(
        f"{where}: the open jaws (finger.jawdist_mm + finger.stroke_mm = {opening_mm:.4g} mm) do "
        f"not clear the part, {extent_mm:.4g} mm long along the closing axis; allowed "
        f"jawdist_mm + stroke_mm > {extent_mm:.4g} mm{hint}"
    )


def check_task(task: TaskSpec, part: geometry.Part | None = None) -> None:
    """Refuse a task that no grasp can succeed in, before any simulation.

    The spec checks its own values (e.g. `finger.force_n` > 0, `FingerSpec`); loading the part
    checks its size for `part.units` (1 mm .. 1 m) and that it is one solid
    (`geometry.load_part`); here the parametrized finger's open jaws must clear the part along
    the closing axis (the imprint finger checks the same in `scene.build_imprint_scene`).

    Raises:
      ConfigError: naming the key and the limit.
    """
    part = task_part(task.part) if part is None else part
    if task.finger.kind == "param":
        f = task.finger
        _jaws_clear(task, part, f.jawdist_mm + f.stroke_mm, f"finger.stroke_mm = {f.stroke_mm!r}")


@functools.lru_cache(maxsize=8)
def jitted_evaluate(task: TaskSpec):
    """`jax.jit(evaluate_batch)` for a task, shared by callers (one compile per batch size)."""
    return jax.jit(lambda key, design: evaluate_batch(key, design, task=task))


def step_bounds(task: TaskSpec) -> tuple[float, float]:
    return math.radians(task.vision.table_step_deg), math.radians(task.optimize.max_theta_step_deg)


# ---------------------------------------------------------------------------------------------
# Rollouts inside evaluate_batch


def _context(ctx: TaskContext | None, task: TaskSpec | None) -> TaskContext:
    if (ctx is None) == (task is None):
        raise TypeError(
            "pass the task's context (`ctx = mjxgrip.prepare(task)`) or task=, not both"
        )
    return task_context(task) if ctx is None else ctx


def _rollouts(ctx: TaskContext, finger: geometry.FingerParams, perts: jax.Array) -> grasp.Snapshots:
    """Snapshots (D, P) for designs `finger` (D,) and per-design perturbations (D, P, 3)."""
    task, sc = ctx.task, ctx.scene
    if ctx.engine == "mjx":
        return grasp.simulate_designs_mjx(
            ctx.mjx_model,
            sc,
            task,
            finger,
            perts,
            impl=ctx.impl,
            max_worlds=task.engine.max_worlds,
        )

    d, p = perts.shape[0], perts.shape[1]
    nq, nv = sc.model.nq, sc.model.nv
    f32 = jnp.float32
    shapes = grasp.Snapshots(
        jax.ShapeDtypeStruct((d, p, nq), f32),
        jax.ShapeDtypeStruct((d, p, nq), f32),
        jax.ShapeDtypeStruct((d, p, nq), f32),
        jax.ShapeDtypeStruct((d, p, nv), f32),
        jax.ShapeDtypeStruct((d, p), f32),
        jax.ShapeDtypeStruct((d, p, 3), f32),
        jax.ShapeDtypeStruct((d, p), f32),
    )

    def host(finger_np, perts_np):
        snaps = grasp.simulate_c(
            sc, task, finger_np, np.asarray(perts_np), num_threads=task.engine.num_threads
        )
        return grasp.Snapshots(*(np.asarray(x, np.float32) for x in snaps))

    return jax.pure_callback(host, shapes, finger, perts, vmap_method="sequential")


def vision_perturbations(key, table, errors: jax.Array, num: int) -> jax.Array:
    """Grasp perturbations (num, 3) caused by matcher errors (S, 3) of one design on the
    vision table's (`vision.VisionTable`) scenes.

    The gripper is placed at the *estimated* pose; the part's true pose in the gripper frame is
    then R(-theta_est) (p_true - p_est) and theta_true - theta_est. Indices are drawn with `key`,
    shared by every design of a batch (common random numbers).
    """
    idx = jax.random.randint(key, (num,), 0, errors.shape[0])
    truth = table.truth[idx]
    err = errors[idx]
    theta_est = truth[:, 2] + err[:, 2]
    c, s = jnp.cos(-theta_est), jnp.sin(-theta_est)
    dx, dy = -err[:, 0], -err[:, 1]
    return jnp.stack([c * dx - s * dy, s * dx + c * dy, -err[:, 2]], -1)


def vision_stats(table, errors: jax.Array, step: jax.Array) -> tuple[jax.Array, ...]:
    ang = jnp.abs(errors[:, 2])
    pos = jnp.linalg.norm(errors[:, :2], axis=-1)
    gross = (ang > jnp.maximum(table.gross_angle_rad, step)) | (pos > table.gross_position_m)
    ok = ~gross
    n = jnp.maximum(ok.sum(), 1)

    def std(x):
        m = jnp.where(ok, x, 0.0).sum() / n
        return jnp.sqrt(jnp.where(ok, (x - m) ** 2, 0.0).sum() / n)

    return (
        std(errors[:, 2]),
        0.5 * (std(errors[:, 0]) + std(errors[:, 1])),
        jnp.percentile(ang, 99.0),
        jnp.percentile(pos, 99.0),
        gross.mean(),
    )


def vision_side(table, runtime_model, step: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Matcher errors (D, S, 3), template counts (D,) and runtime per pick (D,) of steps (D,),
    from a vision table and runtime model (`vision.VisionTable`, `vision.RuntimeModel`)."""
    errors = jax.vmap(lambda s: vision.errors_for_step(table, s))(step)
    num_t = vision.num_templates_for_step(step, table.range_rad)
    return errors, num_t, vision.predict_runtime_s(runtime_model, num_t)


def _manufacturing(ctx: TaskContext, finger: geometry.FingerParams) -> tuple[jax.Array, ...]:
    """Stress index, volume index and sanity flag (D,) of fingers (D,)."""
    cut = ctx.task.finger.cut
    return (
        geometry.stress_index(finger, cut, ctx.task.align.stress_limit_mpa * 1e6),
        geometry.volume_index(finger, cut, ctx.volume_limit_m3),
        geometry.finger_sanity(finger, cut),
    )


def evaluate_batch(
    key: jax.Array,
    design: Design,
    ctx: TaskContext | None = None,
    *,
    task: TaskSpec | None = None,
) -> Metrics:
    """Evaluate a batch of joint finger + vision designs.

    Pure and un-jitted (jit it at the top, with `task` static); works under jit, vmap and
    lax.scan and traces once per task and batch size. On the MJX engine all D x (grid +
    compensation grasps) rollouts run as batches of worlds: `engine.max_worlds` (16384) caps the
    worlds per call (sequential chunks of whole designs, same rollouts), which bounds the GPU
    memory and keeps MuJoCo Warp at its fastest batch.

    Args:
      key: PRNG key; draws the grasp perturbations from each design's vision errors (the same
        draws for every design of the batch: common random numbers).
      design: `Design` with leading batch axis (D,): FingerParams in SI units (see
        `mjxgrip.geometry.PARAM_BOUNDS`) and `VisionParams.theta_step_rad` in
        [vision.table_step_deg, optimize.max_theta_step_deg] (radians). Validate host-side
        inputs with `check_design` first: inside a trace values cannot be checked.
      ctx: the task's context (`prepare(task)`), closed over or static under jit.
      task: instead of `ctx` (compatibility): the task (static); its context is
        `task_context(task)`.

    Returns:
      `Metrics` with leading axis (D,).
    """
    ctx = _context(ctx, task)
    task = ctx.task
    finger, step = design.finger, jnp.asarray(design.vision.theta_step_rad, jnp.float32)
    num_designs = step.shape[0]

    with jax.named_scope("vision"):
        errors, num_t, runtime = vision_side(ctx.table, ctx.runtime_model, step)
        stats = jax.vmap(lambda e, s: vision_stats(ctx.table, e, s))(errors, step)

    with jax.named_scope("perturb"):
        nv = task.align.num_compensation_grasps
        vis = jax.vmap(lambda e: vision_perturbations(key, ctx.table, e, nv))(errors)  # (D, nv, 3)
        grid = jnp.broadcast_to(jnp.asarray(ctx.grid), (num_designs,) + ctx.grid.shape)
        perts = jnp.concatenate([grid, vis], axis=1)

    with jax.named_scope("rollout"):
        snaps = _rollouts(ctx, finger, perts)

    with jax.named_scope("outcomes"):
        out = grasp.classify(ctx.scene, task, snaps, finger.stroke, nominal=ctx.centre)
        g = ctx.grid.shape[0]
        grid_out = jax.tree_util.tree_map(lambda x: x[:, :g], out)
        am = grasp.alignment_metrics(
            grid_out, jnp.asarray(ctx.grid), ignore_yaw=task.part.symmetry == "axial"
        )
        box = grasp.capability_box(
            grid_out.aligned.reshape((num_designs,) + ctx.grid_shape), task.perturb
        )
        comp = out.aligned[:, g:].mean(-1)
        sim_failure = (out.status == grasp.Status.SIM_FAILURE).mean(-1)

    with jax.named_scope("manufacturing"):
        stress, volume, sane = _manufacturing(ctx, finger)

    objective = optimize.joint_objective(
        runtime, comp, stress, sane, target_rate=task.align.target_rate, spec=task.optimize
    )
    return Metrics(
        vision_angle_std_rad=stats[0],
        vision_pos_std_m=stats[1],
        vision_angle_p99_rad=stats[2],
        vision_pos_p99_m=stats[3],
        vision_gross_rate=stats[4],
        num_templates=num_t.astype(jnp.float32),
        runtime_s=runtime,
        capability_box=box,
        success_rate=am.success_rate,
        alignment_rate=am.alignment_rate,
        variance_alignment=am.variance_alignment,
        compensation_rate=comp,
        sim_failure_rate=sim_failure,
        stress_index=stress,
        volume_index=volume,
        sane=sane,
        objective=objective,
    )


def compensation_draws(
    keys: jax.Array,
    design: Design,
    ctx: TaskContext | None = None,
    *,
    task: TaskSpec | None = None,
) -> dict[str, jax.Array]:
    """Compensation rates of designs on several draws of vision-drawn grasps, without the grid.

    For each key the same grasps as `evaluate_batch(key, design, task=task)` draws, all draws in
    one batch of rollouts plus each design's nominal grasp (the reference of its in-hand pose),
    so `compensation_rate[:, k]` is `evaluate_batch`'s for `keys[k]`, for about half the
    rollouts where only the rate matters (the final design's re-selection). Pure and un-jitted,
    like `evaluate_batch`.

    Args:
      keys: (K,) PRNG keys, one per draw.
      design: `Design` with leading batch axis (D,).
      ctx: the task's context (`prepare`); or `task` (compatibility), as for `evaluate_batch`.

    Returns:
      {"compensation_rate": (D, K), "runtime_s", "stress_index", "sane": (D,)}.
    """
    ctx = _context(ctx, task)
    task = ctx.task
    finger, step = design.finger, jnp.asarray(design.vision.theta_step_rad, jnp.float32)
    num_designs, num_draws = step.shape[0], keys.shape[0]
    nv = task.align.num_compensation_grasps
    errors, _, runtime = vision_side(ctx.table, ctx.runtime_model, step)
    vis = jax.vmap(lambda k: jax.vmap(lambda e: vision_perturbations(k, ctx.table, e, nv))(errors))(
        keys
    )  # (K, D, nv, 3)
    vis = jnp.moveaxis(vis, 0, 1).reshape(num_designs, num_draws * nv, 3)
    nominal = jnp.broadcast_to(jnp.asarray(ctx.grid[ctx.centre]), (num_designs, 1, 3))
    snaps = _rollouts(ctx, finger, jnp.concatenate([nominal, vis], axis=1))
    out = grasp.classify(ctx.scene, task, snaps, finger.stroke, nominal=0)
    stress, _, sane = _manufacturing(ctx, finger)
    return {
        "compensation_rate": out.aligned[:, 1:].reshape(num_designs, num_draws, nv).mean(-1),
        "runtime_s": runtime,
        "stress_index": stress,
        "sane": sane,
    }
