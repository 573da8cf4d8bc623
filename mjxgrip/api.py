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
model) is built once per task by `task_context(task)` and cached.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import json
import logging
import math
import threading
import time
import warnings
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjxgrip import geometry, grasp, optimize
from mjxgrip import scene as scene_lib
from mjxgrip.config import ConfigError, OptimizeSpec, PartSpec, TaskSpec, task_to_dict
from mjxgrip.parallel import host_jit

log = logging.getLogger("mjxgrip")

__all__ = [
    "VisionParams",
    "Design",
    "Metrics",
    "TaskContext",
    "task_context",
    "resolve_engine",
    "resolve_impl",
    "engine_label",
    "initial_design",
    "check_design",
    "check_task",
    "evaluate_batch",
    "align_report",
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
    from mjxgrip import vision

    spec = task.vision
    al = task.align
    if al.runtime_per_template_s > 0:
        return vision.RuntimeModel(
            intercept_s=jnp.float32(al.runtime_intercept_s),
            per_template_s=jnp.float32(al.runtime_per_template_s),
            label="config",
        )
    from mjxgrip.vision.report import measure_runtime

    # Four template counts; `measure_runtime` fits the line (non-negative intercept and slope).
    be = spec.runtime_backend
    n = spec.runtime_images
    if images is None or images.shape[0] < n:
        images, _ = vision.render_scene_set(jax.random.key(spec.seed + 1), task, n)
    rt = measure_runtime(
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


def _vision_key(task: TaskSpec) -> TaskSpec:
    """The part of a task that the vision table and runtime model depend on (not the finger, not
    the initial rotation step): tasks that differ elsewhere share them."""
    return TaskSpec(
        part=task.part,
        vision=dataclasses.replace(task.vision, theta_step_deg=1.0),
        align=dataclasses.replace(task.align, target_rate=0.5),
        optimize=OptimizeSpec(max_theta_step_deg=task.optimize.max_theta_step_deg),
    )


# Vision states given by the caller (a resumed run's own), used before the cache or computing.
_PINNED: dict[TaskSpec, tuple[Any, Any, dict[str, Any]]] = {}


def pin_vision_state(vtask: TaskSpec, state: tuple[Any, Any, dict[str, Any]]) -> None:
    """Use `state` = (VisionTable, RuntimeModel, info) for the vision task `vtask`
    (`_vision_key(task)`) in this process: `mjxgrip run --resume` pins the interrupted run's.
    Call it before the task is first evaluated (its context is built once)."""
    _PINNED[vtask] = state


@functools.lru_cache(maxsize=4)
def _vision_state(vtask: TaskSpec) -> tuple[Any, Any, dict[str, Any]]:
    """(VisionTable, RuntimeModel, where they came from) of a vision task: pinned by the caller
    (`pin_vision_state`), from the on-disk cache (`mjxgrip.cache`) when this machine has
    computed them before, else computed now."""
    from mjxgrip import cache, vision

    if vtask in _PINNED:
        return _PINNED[vtask]
    t0 = time.perf_counter()
    cached = cache.load_vision_state(vtask)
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
    # model times banks taken from the table's templates, on its first scenes. On an
    # accelerator it runs in a thread beside the scoring (an OpenCV timing on one CPU core,
    # the scoring on the device); on a CPU-only host the scoring's XLA work takes every core,
    # so they run one after the other: a timing beside it would measure the contention.
    grid, bank, images, truth = timed(
        "inputs",
        lambda: vision.table_inputs(
            jax.random.key(vtask.vision.seed),
            vtask,
            num_scenes=vtask.align.num_vision_scenes,
            max_step_deg=vtask.optimize.max_theta_step_deg,
        ),
    )
    beside = jax.default_backend() != "cpu"

    def model_fn():
        return _runtime_model(vtask, bank=bank, images=images)

    with ThreadPoolExecutor(1, thread_name_prefix="mjxgrip-runtime") as pool:
        model_future = pool.submit(timed, "model", model_fn) if beside else None
        table = timed(
            "scores",
            lambda: jax.block_until_ready(
                vision.table_from_inputs(vtask, grid, bank, images, truth)
            ),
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
    return table, model, cache.save_vision_state(vtask, table, model)


def task_context(task: TaskSpec) -> TaskContext:
    """Build (once per task) the scene, MJX model, perturbation grid, vision table and runtime
    model. Safe to call inside a jit trace (the first `evaluate_batch` of a task usually is):
    the host-side preparation then runs eagerly, not staged into the caller's graph."""
    with jax.ensure_compile_time_eval():
        return _task_context(task)


def _in_thread(fn: Callable[..., Any], *args: Any, name: str) -> Future:
    """`fn(*args)` in a new daemon thread; its result or exception comes through the Future."""
    future: Future = Future()

    def run():
        if future.set_running_or_notify_cancel():
            try:
                future.set_result(fn(*args))
            except BaseException as e:  # noqa: BLE001 - handed to the caller through the future
                future.set_exception(e)

    threading.Thread(target=run, name=name, daemon=True).start()
    return future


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


@functools.lru_cache(maxsize=8)
def _task_context(task: TaskSpec) -> TaskContext:
    check_perturb_mode(task)
    grasp.check_grid_centred(task.perturb)
    part = task_part(task.part)
    check_task(task, part)
    engine, impl = resolve_engine(task), resolve_impl(task)
    # The vision state does not depend on the scene: it is computed in a thread while the scene
    # compiles and its model goes to the device (MuJoCo Warp's set-up, seconds on a GPU). A
    # daemon thread, so that an error here is raised at once, not after the vision state.
    vision_future = _in_thread(_vision_state, _vision_key(task), name="mjxgrip-vision")
    sc = scene_lib.build_scene(task, part)
    mx = None
    if engine == "mjx":
        mx = grasp.put_model(sc.model, impl)
    grid, shape = grasp.grid_perturbations(task.perturb)
    centre = grasp.grid_centre(shape)
    table, runtime_model, vision_source = vision_future.result()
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
    lo, hi = _step_bounds(task)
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


def _step_bounds(task: TaskSpec) -> tuple[float, float]:
    return math.radians(task.vision.table_step_deg), math.radians(task.optimize.max_theta_step_deg)


# ---------------------------------------------------------------------------------------------
# Rollouts inside evaluate_batch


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


def _vision_perturbations(key, table, errors: jax.Array, num: int) -> jax.Array:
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


def _vision_stats(table, errors: jax.Array, step: jax.Array) -> tuple[jax.Array, ...]:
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


def _vision_side(table, runtime_model, step: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Matcher errors (D, S, 3), template counts (D,) and runtime per pick (D,) of steps (D,),
    from a vision table and runtime model (`vision.VisionTable`, `vision.RuntimeModel`)."""
    from mjxgrip import vision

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


def evaluate_batch(key: jax.Array, design: Design, *, task: TaskSpec) -> Metrics:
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
      task: the task (static).

    Returns:
      `Metrics` with leading axis (D,).
    """
    ctx = task_context(task)
    finger, step = design.finger, jnp.asarray(design.vision.theta_step_rad, jnp.float32)
    num_designs = step.shape[0]

    with jax.named_scope("vision"):
        errors, num_t, runtime = _vision_side(ctx.table, ctx.runtime_model, step)
        stats = jax.vmap(lambda e, s: _vision_stats(ctx.table, e, s))(errors, step)

    with jax.named_scope("perturb"):
        nv = task.align.num_compensation_grasps
        vis = jax.vmap(lambda e: _vision_perturbations(key, ctx.table, e, nv))(errors)  # (D, nv, 3)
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


def compensation_draws(keys: jax.Array, design: Design, *, task: TaskSpec) -> dict[str, jax.Array]:
    """Compensation rates of designs on several draws of vision-drawn grasps, without the grid.

    For each key the same grasps as `evaluate_batch(key, design, task=task)` draws, all draws in
    one batch of rollouts plus each design's nominal grasp (the reference of its in-hand pose),
    so `compensation_rate[:, k]` is `evaluate_batch`'s for `keys[k]`, for about half the
    rollouts where only the rate matters (the final design's re-selection). Pure and un-jitted,
    like `evaluate_batch`.

    Args:
      keys: (K,) PRNG keys, one per draw.
      design: `Design` with leading batch axis (D,).
      task: the task (static).

    Returns:
      {"compensation_rate": (D, K), "runtime_s", "stress_index", "sane": (D,)}.
    """
    ctx = task_context(task)
    finger, step = design.finger, jnp.asarray(design.vision.theta_step_rad, jnp.float32)
    num_designs, num_draws = step.shape[0], keys.shape[0]
    nv = task.align.num_compensation_grasps
    errors, _, runtime = _vision_side(ctx.table, ctx.runtime_model, step)
    vis = jax.vmap(
        lambda k: jax.vmap(lambda e: _vision_perturbations(k, ctx.table, e, nv))(errors)
    )(keys)  # (K, D, nv, 3)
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


# ---------------------------------------------------------------------------------------------
# mjxgrip align


def outcome_map_figure(aligned, status, grid_shape, spec, box, title: str):
    """`mjxgrip align`'s outcome map as a matplotlib Figure (object API): the fraction aligned
    over dx x dtheta with the capability box, and the outcome classes at dx = 0."""
    import matplotlib.colors
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    xs, ys, ts = grasp.grid_axes(spec)
    a = np.asarray(aligned, float).reshape(grid_shape)
    st = np.asarray(status).reshape(grid_shape)
    frac = a.mean(axis=1)  # over y: (nx, nt)
    fail = (st == grasp.Status.SIM_FAILURE).mean(axis=1)
    fig = Figure(figsize=(11, 4.2))
    axes = fig.subplots(1, 2)
    ext = [math.degrees(ts[0]), math.degrees(ts[-1]), xs[0] * 1e3, xs[-1] * 1e3]
    dt = math.degrees(ts[1] - ts[0]) / 2 if len(ts) > 1 else 0.5
    dx = (xs[1] - xs[0]) * 1e3 / 2 if len(xs) > 1 else 0.5
    ext = [ext[0] - dt, ext[1] + dt, ext[2] - dx, ext[3] + dx]
    im = axes[0].imshow(
        frac, origin="lower", aspect="auto", extent=ext, vmin=0, vmax=1, cmap="viridis"
    )
    hx, hy, ht = (float(v) for v in box)
    axes[0].add_patch(
        Rectangle(
            (-math.degrees(ht), -hx * 1e3),
            2 * math.degrees(ht),
            2 * hx * 1e3,
            fill=False,
            ec="red",
            lw=2,
            label=f"capability box (+-{hy * 1e3:.1f} mm in y)",
        )
    )
    axes[0].set_xlabel("perturbation dtheta [deg]")
    axes[0].set_ylabel("perturbation dx (closing axis) [mm]")
    axes[0].set_title("fraction aligned (over dy)")
    axes[0].legend(loc="upper right", fontsize=8)
    fig.colorbar(im, ax=axes[0], label="fraction aligned")
    mid = grid_shape[0] // 2
    cls = st[mid]  # (ny, nt) at dx = 0
    # one colour per grasp.Status, in its order (SUCCESS: success but misaligned)
    colour = {
        grasp.Status.SUCCESS: "#2a9d8f",
        grasp.Status.SLIPPED: "#e9c46a",
        grasp.Status.DROPPED: "#f4a261",
        grasp.Status.MISSED: "#e76f51",
        grasp.Status.SIM_FAILURE: "#6d597a",
        grasp.Status.NOT_LIFTED: "#b5838d",
        grasp.Status.UNSETTLED: "#9c6644",
        grasp.Status.APPROACH_COLLISION: "#adb5bd",
    }
    status_colours = [colour[s] for s in grasp.Status]
    cmap = matplotlib.colors.ListedColormap(status_colours)
    ext2 = [ext[0], ext[1], ys[0] * 1e3 - 0.5, ys[-1] * 1e3 + 0.5]
    shown = np.where(np.asarray(aligned).reshape(grid_shape)[mid], -1, cls)
    cmap2 = matplotlib.colors.ListedColormap(["#1d3557"] + list(cmap.colors))
    axes[1].imshow(
        shown + 1,
        origin="lower",
        aspect="auto",
        extent=ext2,
        vmin=-0.5,
        vmax=len(cmap2.colors) - 0.5,
        cmap=cmap2,
        interpolation="nearest",
    )
    axes[1].set_xlabel("perturbation dtheta [deg]")
    axes[1].set_ylabel("perturbation dy (lateral) [mm]")
    names = ["aligned", "success, misaligned"] + [
        s.name.lower().replace("_", " ") for s in list(grasp.Status)[1:]
    ]
    handles = [Rectangle((0, 0), 1, 1, color=c) for c in cmap2.colors]
    axes[1].legend(handles, names, fontsize=7, loc="upper right")
    axes[1].set_title("outcome at dx = 0")
    fig.suptitle(title + (f"   (sim failures {fail.mean():.1%})" if fail.any() else ""))
    fig.tight_layout()
    return fig


def _plot_outcome_map(path: Path, aligned, status, grid_shape, spec, box, title: str) -> None:
    outcome_map_figure(aligned, status, grid_shape, spec, box, title).savefig(path, dpi=120)


_in_hand_host = host_jit(grasp._in_hand, static_argnums=(0, 1))  # [x, y, yaw, z - hand z]


def symmetry_report(task: TaskSpec, part: geometry.Part) -> dict[str, Any]:
    """The part's rotational symmetry as configured (`part.symmetry`) and as detected from its
    mesh (`geometry.detect_symmetry`); warns (UserWarning) when they differ, since the yaw check
    then either means nothing (a symmetric part checked as "none") or passes turned parts."""
    found, order = geometry.detect_symmetry(part.mesh)
    key, key_order = task.part.symmetry, task.part.symmetry_order
    out: dict[str, Any] = {
        "symmetry": key,
        "symmetry_order": key_order,
        "detected": found,
        "detected_order": order,
    }
    if (found, order) != (key, key_order):
        said = f"'n-fold' with part.symmetry_order = {order}" if found == "n-fold" else repr(found)
        out["note"] = (
            f"the part's mesh looks {said} about the vertical, but part.symmetry = {key!r}"
            + (f" (order {key_order})" if key == "n-fold" else "")
            + f": the yaw check works modulo the key; set part.symmetry = {found!r}"
            + (f" and part.symmetry_order = {order}" if found == "n-fold" else "")
            + " if the part's function has that symmetry too"
        )
        warnings.warn(out["note"], UserWarning, stacklevel=3)
    return out


def _align_pictures(task, sc, params, perts, outc, centre: int, out: Path) -> dict[str, Any]:
    """`render.outcome_pictures` of the grid: the nominal grasp, the worst aligned grasp and the
    most frequent failure (and a GIF of the nominal rollout)."""
    from mjxgrip import render

    one = jax.tree_util.tree_map(lambda x: None if x is None else np.asarray(x)[0], outc)
    return render.outcome_pictures(sc, task, params, perts, one, centre, out)


def align_report(task: TaskSpec, out_dir: str | Path, *, progress: bool = True) -> dict[str, Any]:
    """`mjxgrip align`: the alignment capability of the task's finger over the perturbation grid.

    Writes into `out_dir`: `outcome_map.png` (fraction aligned over dx x dtheta with the
    capability box, outcome classes at dx = 0), `outcomes.csv` (every grid grasp),
    `metrics.json` (all metrics and the resolved config), `finger.stl` (mm), `grasp_nominal.png`,
    `grasp_worst_aligned.png`, `grasp_failure.png` (the end of the close and of the hold from two
    views, `mjxgrip.render`; those that exist) and `grasp_nominal.gif` (the rollout). With
    `finger.kind = "imprint"` the two fingers differ: `finger_left.stl` and `finger_right.stl`
    (mm, each in its finger frame) replace `finger.stl`, and metrics.json gains an "imprint"
    block (pieces, volumes, decomposition deviations per finger).

    Returns:
      The metrics dict written to metrics.json.
    """
    from tqdm.auto import tqdm

    from mjxgrip.files import check_writable_dir

    check_perturb_mode(task, "mjxgrip align")
    grasp.check_grid_centred(task.perturb)
    out = check_writable_dir(out_dir, "the output folder (--out)")
    params = geometry.FingerParams.from_spec(task.finger)
    imprint = task.finger.kind == "imprint"
    # an imprint finger has no cut-out parameters; its blank, jaw and force bounds still apply
    geometry.check_finger_params(params, "flat" if imprint else task.finger.cut)
    engine = resolve_engine(task)
    part = task_part(task.part)
    check_task(task, part)  # before any simulation
    symmetry = symmetry_report(task, part)
    if imprint:
        sc, fingers = scene_lib.build_imprint_scene(task, part)
    else:
        sc = scene_lib.build_scene(task, part)
    perts, shape = grasp.grid_perturbations(task.perturb)
    centre = grasp.grid_centre(shape)
    batch = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], params)
    t0 = time.perf_counter()
    bar = tqdm(
        total=len(perts), desc=f"grasps ({engine_label(task)})", unit="grasp", disable=not progress
    )
    if engine == "c":
        snaps = grasp.simulate_c(
            sc,
            task,
            batch,
            perts,
            num_threads=task.engine.num_threads,
            chunk=256,
            progress=bar.update,
        )
    else:
        impl = resolve_impl(task)
        mx = grasp.put_model(sc.model, impl)
        bm, axes = scene_lib.apply_designs_mjx(mx, sc, jax.tree_util.tree_map(jnp.asarray, batch))
        chunk = 8192
        d0 = grasp.make_template_data(sc.model, impl, min(chunk, len(perts)))
        fn = jax.jit(lambda m, p: grasp.simulate_mjx(m, axes, sc, task, p, data=d0))
        parts = []
        for s in range(0, len(perts), chunk):
            p = perts[s : s + chunk]
            pad = chunk - len(p) if len(perts) > chunk else 0
            res = fn(bm, jnp.asarray(np.concatenate([p, np.zeros((pad, 3), np.float32)])))
            num = len(p)
            parts.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[:, :num], res))  # noqa: B023
            bar.update(len(p))
        snaps = grasp.Snapshots(*(np.concatenate(xs, axis=1) for xs in zip(*parts, strict=True)))
    bar.close()
    sim_s = time.perf_counter() - t0
    outc = grasp.classify_host(sc, task, snaps, batch.stroke, nominal=centre)
    axial = task.part.symmetry == "axial"
    am = host_jit(grasp.alignment_metrics, static_argnames="ignore_yaw")(
        outc, perts, ignore_yaw=axial
    )
    box = host_jit(grasp.capability_box, static_argnums=1)(
        outc.aligned.reshape((1,) + shape), task.perturb
    )[0]
    tie_widths, tied = host_jit(grasp.capability_box_ties, static_argnums=1)(
        outc.aligned.reshape((1,) + shape), task.perturb
    )
    ties = np.asarray(tie_widths)[np.asarray(tied)[0]]
    status = np.asarray(outc.status)[0]
    counts = {s.name.lower(): int((status == s).sum()) for s in grasp.Status}
    blank = float(params.length * params.width * params.depth)
    metrics = {
        "engine": engine,
        "engine_label": engine_label(task),
        "num_grasps": int(len(perts)),
        "simulation_s": sim_s,
        "success_rate": float(am.success_rate[0]),
        "alignment_rate": float(am.alignment_rate[0]),
        "variance_alignment": float(am.variance_alignment[0]),
        "sigma_pos_mm": float(am.sigma_pos_m[0]) * 1e3,
        "sigma_ang_deg": math.degrees(float(am.sigma_ang_rad[0])),
        "capability_box": {
            "dx_mm": float(box[0]) * 1e3,
            "dy_mm": float(box[1]) * 1e3,
            "dtheta_deg": math.degrees(float(box[2])),
        },
        # every box of the maximal normalized volume, best first (the first is capability_box):
        # ties go to the largest smallest normalized half-width, then dx, dy, dtheta
        "capability_box_ties": [
            {
                "dx_mm": float(w[0]) * 1e3,
                "dy_mm": float(w[1]) * 1e3,
                "dtheta_deg": math.degrees(w[2]),
            }
            for w in ties
        ],
        "status_counts": counts,
        "symmetry": symmetry,
        "nominal_in_hand": {
            "x_mm": float(outc.in_hand[0, centre, 0]) * 1e3,
            "y_mm": float(outc.in_hand[0, centre, 1]) * 1e3,
            "theta_deg": math.degrees(float(outc.in_hand[0, centre, 2])),
        },
        "finger": {
            "volume_mm3": float(geometry.finger_volume(params, task.finger.cut)) * 1e9,
            "volume_index": float(geometry.volume_index(params, task.finger.cut, 2 * blank)),
            "stress_index": float(
                geometry.stress_index(params, task.finger.cut, task.align.stress_limit_mpa * 1e6)
            ),
        },
        "config": task_to_dict(task),
    }
    if imprint:
        metrics["finger"], metrics["imprint"] = scene_lib.imprint_metrics(task, fingers)
    metrics["pictures"] = _align_pictures(task, sc, params, perts, outc, centre, out)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    err = np.asarray(outc.error)[0]
    tilt = np.asarray(outc.tilt_rad)[0]
    # the part's height in the hand at the end of the hold (part origin - the hand's grasp
    # height, grasp._in_hand's 4th component) and its change against the nominal grasp
    z_hold = np.asarray(_in_hand_host(sc, task, np.asarray(snaps.qpos_hold, np.float32)))[0, :, 3]
    err_z = np.asarray(outc.err_z)[0]  # its change against the nominal grasp
    rows = [
        "dx_mm,dy_mm,dtheta_deg,status,aligned,err_x_mm,err_y_mm,err_theta_deg,err_tilt_deg,"
        "err_z_mm,z_in_hand_mm"
    ]
    for i, (p, s, a, e) in enumerate(
        zip(perts, status, np.asarray(outc.aligned)[0], err, strict=True)
    ):
        rows.append(
            f"{p[0] * 1e3:.4f},{p[1] * 1e3:.4f},{math.degrees(p[2]):.4f},"
            f"{grasp.Status(int(s)).name.lower()},{int(a)},{e[0] * 1e3:.4f},"
            f"{e[1] * 1e3:.4f},{math.degrees(e[2]):.4f},{math.degrees(tilt[i]):.4f},"
            f"{err_z[i] * 1e3:.4f},{z_hold[i] * 1e3:.4f}"
        )
    (out / "outcomes.csv").write_text("\n".join(rows) + "\n")
    _plot_outcome_map(
        out / "outcome_map.png",
        np.asarray(outc.aligned)[0],
        status,
        shape,
        task.perturb,
        box,
        f"{'imprint' if imprint else task.finger.cut} finger: aligned "
        f"{metrics['alignment_rate']:.1%}, box "
        f"+-{box[0] * 1e3:.1f} mm x +-{box[1] * 1e3:.1f} mm x +-{math.degrees(box[2]):.1f} deg",
    )
    if imprint:
        scene_lib.export_imprint_stls(fingers, out, units="mm")
    else:
        geometry.export_finger_stl(params, task.finger.cut, out / "finger.stl", units="mm")
    return metrics


def load_run_folder(run_dir: str | Path) -> tuple[TaskSpec, str]:
    """The task of an `mjxgrip align` folder (its metrics.json "config") or of an `mjxgrip run`
    folder (its final_design.toml: the run's task with the chosen design), and which file it
    came from.

    Raises:
      InputError: not a folder, or neither file there, or a file that does not parse.
    """
    from mjxgrip.config import InputError, apply_overrides, load_task

    folder = Path(run_dir)
    if not folder.is_dir():
        raise InputError(f"{str(folder)!r} is not a folder (an `mjxgrip align` or `run` output)")
    metrics, design = folder / "metrics.json", folder / "final_design.toml"
    if metrics.is_file():
        try:
            config = json.loads(metrics.read_text(encoding="utf-8"))["config"]
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(
                f"{metrics} holds no readable 'config' ({type(e).__name__}: {e})"
            ) from None
        return apply_overrides(TaskSpec(), config), str(metrics)
    if design.is_file():
        return load_task(design), str(design)
    raise InputError(
        f"{str(folder)!r} holds neither metrics.json (`mjxgrip align`) nor final_design.toml "
        "(`mjxgrip run`)"
    )


def show_report(
    run_dir: str | Path,
    perturbation: Any = (0.0, 0.0, 0.0),
    out_dir: str | Path | None = None,
    **kw: Any,
) -> dict[str, Any]:
    """`mjxgrip show`: render one grasp of the finger of an align or run folder.

    Simulates the nominal grasp and `perturbation` (C MuJoCo, for the outcome), then renders the
    perturbed one (`render.grasp_pictures`: `grasp_<dx>_<dy>_<dtheta>.png` and `.gif`).

    Args:
      run_dir: an `mjxgrip align` or `mjxgrip run` folder (`load_run_folder`).
      perturbation: (3,) [dx_m, dy_m, dtheta_rad].
      out_dir: where the pictures go (default `run_dir/show`).
      **kw: passed to `render.grasp_pictures` (width, height, gif_frames, ...).

    Returns:
      {"task_from", "outcome", "error", "png", "gif", "perturbation"}.
    """
    from mjxgrip import render
    from mjxgrip.files import check_writable_dir

    task, source = load_run_folder(run_dir)
    pert = render._check_perturbation(perturbation)
    out = check_writable_dir(Path(run_dir) / "show" if out_dir is None else out_dir, "--out")
    part = task_part(task.part)
    if task.finger.kind == "imprint":
        sc, _ = scene_lib.build_imprint_scene(task, part)
    else:
        sc = scene_lib.build_scene(task, part)
    params = geometry.FingerParams.from_spec(task.finger)
    batch = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], params)
    perts = np.stack([np.zeros(3), pert])
    snaps = grasp.simulate_c(sc, task, batch, perts, num_threads=task.engine.num_threads)
    outc = grasp.classify_host(sc, task, snaps, batch.stroke, nominal=0)
    status = int(np.asarray(outc.status)[0, 1])
    aligned = bool(np.asarray(outc.aligned)[0, 1])
    outcome = "aligned" if aligned else grasp.Status(status).name.lower()
    if outcome == "success":
        outcome = "misaligned"
    err = np.asarray(outc.error)[0, 1]
    dx_mm, dy_mm, dt_deg = pert[0] * 1e3, pert[1] * 1e3, math.degrees(pert[2])
    stem = f"grasp_{dx_mm:+.2f}mm_{dy_mm:+.2f}mm_{dt_deg:+.2f}deg"
    res = render.grasp_pictures(
        sc,
        task,
        params,
        pert,
        out,
        stem,
        title=f"{outcome}: in-hand error x {err[0] * 1e3:+.2f} mm, y {err[1] * 1e3:+.2f} mm, "
        f"theta {math.degrees(err[2]):+.2f} deg",
        gif=True,
        **kw,
    )
    return {
        "task_from": source,
        "outcome": outcome,
        "error": {
            "x_mm": float(err[0]) * 1e3,
            "y_mm": float(err[1]) * 1e3,
            "theta_deg": math.degrees(float(err[2])),
        },
        "out": str(out),
        **res,
    }
