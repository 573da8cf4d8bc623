"""Grasp evaluation: perturbations, rollouts on two engines, outcomes and alignment metrics.

A rollout runs approach -> close -> lift -> hold on one finger design with the part displaced from
its nominal pose by a perturbation (dx_m, dy_m, dtheta_rad): dx along the closing axis, dy lateral,
dtheta a turn about the vertical through the part origin.

Engines, one meaning:
- MJX (`simulate_mjx`): pure JAX, vmapped over designs x perturbations, jit by the caller; the
  fast path on a GPU.
- C MuJoCo (`simulate_c`): `mujoco.rollout` on all CPU cores; the CPU engine and the oracle.
Both consume the same initial states and the same open-loop control table and return the same
`Snapshots`, so outcomes (`classify`) and metrics are computed by one shared jnp code path.

Shapes: D designs, P perturbations, T steps. Units: SI (m, rad, s).
"""

from __future__ import annotations

import contextlib
import enum
import functools
import math
import os
import re
import threading
import warnings
from collections.abc import Callable, Iterator
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjxgrip import geometry
from mjxgrip import scene as scene_lib
from mjxgrip._jax import host_jit, map_prefix
from mjxgrip.config import ConfigError, PartSpec, PerturbSpec, TaskSpec

__all__ = [
    "Status",
    "Snapshots",
    "Outcomes",
    "AlignMetrics",
    "grid_axes",
    "grid_perturbations",
    "grid_centre",
    "sample_perturbations",
    "control_schedule",
    "initial_qpos",
    "part_reach",
    "jaw_start_m",
    "start_state",
    "simulate_c",
    "c_warnings",
    "simulate_mjx",
    "simulate_designs_mjx",
    "designs_per_call",
    "classify",
    "classify_host",
    "sim_failure_kinds",
    "alignment_metrics",
    "capability_box",
    "capability_box_ties",
    "yaw_period_rad",
    "phase_steps",
]


class Status(enum.IntEnum):
    """Outcome classes of one rollout.

    Never grasped: MISSED, NOT_LIFTED, APPROACH_COLLISION. Grasped but not held as it should be:
    DROPPED, SLIPPED, UNSETTLED. Only SUCCESS can be aligned.
    """

    SUCCESS = 0  # lifted, held still over the hold window, no slip in any direction
    SLIPPED = 1  # lifted, but moved in the hand (x, y, z, yaw) over the lift and hold
    DROPPED = 2  # lifted with the hand, then lost before the end of the hold
    MISSED = 3  # the jaws closed fully without the part between them
    SIM_FAILURE = 4  # NaN, blow-up, or the part far from the hand
    NOT_LIFTED = 5  # the jaws stopped short of closed (on the part, or too weak to move), but
    # the part never left the table with the hand
    UNSETTLED = 6  # in the hand, but still moving in it (or the jaws still moving) at the end
    APPROACH_COLLISION = 7  # the open jaws do not clear the displaced part: a finger lands on it


# A hold is settled when, over its last half (HOLD_WINDOW of the hold phase), the part moves in
# the hand by at most SETTLED_TRAVEL_M along any axis and turns by at most SETTLED_TURN_RAD
# (about a fifth of the default alignment tolerances), and the jaw travels at most
# SETTLED_JAW_TRAVEL_M: a rattling grip moves the jaw by a millimetre. Ranges of position, not
# speeds: MJX's JAX implementation holds a part with a high-frequency jitter that C MuJoCo does
# not show (speeds of 14-34 mm/s; over the 50 ms window 24-56 um and 0.11-0.17 deg, C MuJoCo
# < 1 um; the default lever at four perturbations, CPU).
HOLD_WINDOW = 0.5
SETTLED_TRAVEL_M = 1e-4
SETTLED_TURN_RAD = math.radians(0.25)
SETTLED_JAW_TRAVEL_M = 1e-4


class Snapshots(NamedTuple):
    """States an engine reports per rollout (leading shape (..., ))."""

    qpos_close: jax.Array  # (..., nq) at the end of the close phase
    qpos_lift: jax.Array  # (..., nq) at the end of the lift
    qpos_hold: jax.Array  # (..., nq) at the end of the hold
    qvel_hold: jax.Array  # (..., nv) at the end of the hold
    time_hold: jax.Array  # (...,) simulated time at the end; C MuJoCo resets an unstable
    # simulation to t = 0, so a short time flags a blow-up there
    # (..., 3) over the hold window (`hold_window_steps`): the part's largest travel in the hand
    # along an axis (m), its turn about the vertical (rad), the jaw's travel (m), each max - min;
    # None: not recorded (no settled check)
    hold_motion: jax.Array | None = None
    # (...,) the open jaws' face-to-part clearance at the start (m): < 0 when a finger would land
    # on the displaced part (APPROACH_COLLISION); None: not checked
    jaw_clearance: jax.Array | None = None


class Outcomes(NamedTuple):
    """Per-rollout results (leading shape (..., ))."""

    status: jax.Array  # int32 Status
    # (..., 3) in-hand pose error [dx_m, dy_m, dtheta_rad] vs the nominal grasp; dtheta modulo
    # the part's symmetry (0 for an axial part)
    error: jax.Array
    tilt_rad: jax.Array  # in-hand tilt change vs the nominal grasp
    aligned: jax.Array  # bool: success and within the AlignSpec tolerances
    in_hand: jax.Array  # (..., 3) final in-hand pose [x_m, y_m, yaw_rad]
    err_z: jax.Array | None = None  # (...,) final in-hand height vs the nominal grasp (m)


class AlignMetrics(NamedTuple):
    """Per-design quality indices over a perturbation set."""

    success_rate: jax.Array
    alignment_rate: jax.Array
    # A = aligned fraction * mean(max(0, 1 - sigma/sigma_exp)) over pos and ang of the aligned
    variance_alignment: jax.Array
    sigma_pos_m: jax.Array  # over the aligned grasps
    sigma_ang_rad: jax.Array


# ---------------------------------------------------------------------------------------------
# Perturbations


def grid_axes(spec: PerturbSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid's axes: dx (m), dy (m) and dtheta (rad) values, each ascending."""
    ax = lambda lo, hi, n, s: np.linspace(lo, hi, int(n)) * s  # noqa: E731
    return (
        ax(*spec.x_mm, 1e-3),
        ax(*spec.y_mm, 1e-3),
        ax(*spec.theta_deg, math.pi / 180),
    )


def grid_perturbations(spec: PerturbSpec) -> tuple[np.ndarray, tuple[int, int, int]]:
    """The regular perturbation grid.

    Returns:
      (perturbations (nx*ny*nt, 3) float32 [dx_m, dy_m, dtheta_rad] in C order over (x, y, theta),
      grid shape (nx, ny, nt)).
    """
    xs, ys, ts = grid_axes(spec)
    grid = np.stack(np.meshgrid(xs, ys, ts, indexing="ij"), axis=-1).reshape(-1, 3)
    return grid.astype(np.float32), (len(xs), len(ys), len(ts))


def grid_centre(shape: tuple[int, int, int]) -> int:
    """Row of `grid_perturbations` holding the grid's centre (the unperturbed grasp of a centred
    grid, `check_grid_centred`): the reference of the in-hand pose in `classify(nominal=...)`."""
    return int(np.ravel_multi_index(tuple(n // 2 for n in shape), shape))


def sample_perturbations(key: jax.Array, spec: PerturbSpec, num: int) -> jax.Array:
    """`num` perturbations uniform in +-sigma per axis; sample i is the same at any `num`.

    Returns:
      (num, 3) float32 [dx_m, dy_m, dtheta_rad].
    """
    sigma = jnp.array(
        [spec.sigma_x_mm * 1e-3, spec.sigma_y_mm * 1e-3, math.radians(spec.sigma_theta_deg)],
        jnp.float32,
    )
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(num))
    u = jax.vmap(lambda k: jax.random.uniform(k, (3,), jnp.float32, -1.0, 1.0))(keys)
    return u * sigma


# ---------------------------------------------------------------------------------------------
# Schedule and initial state


def phase_steps(task: TaskSpec) -> tuple[int, int, int, int]:
    """Steps of approach, close, lift and hold."""
    dt = task.sim.timestep_s
    n = lambda s: max(1, int(round(s / dt)))  # noqa: E731
    # no approach phase at approach_s = 0: the hand then starts at its grasp height
    na = int(round(task.sim.approach_s / dt))
    return na, n(task.sim.close_s), n(task.sim.lift_s), n(task.sim.hold_s)


def control_schedule(task: TaskSpec) -> np.ndarray:
    """The open-loop control table, (T, nu) float32, columns [lift target m, left, right jaw
    speed m/s].

    Approach (none at `approach_s = 0`, the default): the hand descends from APPROACH_HEIGHT_M
    to its grasp height, jaws still. Close,
    lift and hold: each jaw servo's target (its actuator's activation, started at the jaw's
    start opening, `jaw_start_m`) runs closed at `close_speed_mm_s` up to its range past the
    closed stop, so a blocked jaw's servo saturates at the design's force clamp. Lift: a smooth
    (cosine) ramp of the lift target to `lift_mm`. Hold: the hand held.
    """
    na, nc, nl, nh = phase_steps(task)
    lift = task.sim.lift_mm * 1e-3
    approach = np.linspace(scene_lib.approach_height_m(task), 0.0, na)
    ramp = 0.5 - 0.5 * np.cos(np.linspace(0.0, math.pi, nl))
    z = np.concatenate([approach, np.zeros(nc), lift * ramp, np.full(nh, lift)])
    speed = task.sim.close_speed_mm_s * 1e-3
    jaw = np.concatenate([np.zeros(na), np.full(nc + nl + nh, speed)])
    return np.stack([z, jaw, jaw], axis=-1).astype(np.float32)


def part_reach(scene: scene_lib.Scene, perturbations: jax.Array) -> jax.Array:
    """How far the displaced part reaches along the closing axis on either side of the hand
    axis: max |x| of its hull vertices, (P,) metres."""
    p = jnp.asarray(perturbations, jnp.float32)
    v = jnp.asarray(np.concatenate([np.asarray(h.vertices) for h in scene.part.hulls]), jnp.float32)
    c, s = jnp.cos(p[:, 2:3]), jnp.sin(p[:, 2:3])
    x = v[None, :, 0] * c - v[None, :, 1] * s + p[:, 0:1]
    return jnp.abs(x).max(-1)


def jaw_start_m(opening_m: jax.Array, half_stroke_m: jax.Array, reach_m: jax.Array) -> jax.Array:
    """Where each jaw starts (its slide joint's position, 0 = fully open): as far closed as
    leaves `scene.JAW_START_CLEARANCE_M` between its face and the part (the kinematics of the
    perturbed pose), so a rollout does not simulate the jaws' free travel. A part that the open
    jaws do not clear starts them fully open."""
    start = opening_m / 2 - reach_m - scene_lib.JAW_START_CLEARANCE_M
    xp = jnp if isinstance(start, jax.Array) else np  # numpy stays on the host (C engine)
    return xp.clip(start, 0.0, half_stroke_m)


def start_state(
    scene: scene_lib.Scene, params: geometry.FingerParams, perturbations: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Host-side start of C-engine rollouts of ONE design (unbatched `params`) and perturbations
    (P, 3): qpos (P, nq) with the jaws at `jaw_start_m`, the jaw servos' activations (P, na) (the
    servo targets, at the jaws) and the open jaws' face-to-part clearance (P,) (m)."""
    perts = np.asarray(perturbations, np.float32).reshape(-1, 3)
    qpos = np.asarray(_initial_qpos_host(scene, perts), np.float64)
    reach = np.asarray(_part_reach_host(scene, perts), np.float64)
    opening = float(np.asarray(params.jawdist) + np.asarray(params.stroke))
    start = jaw_start_m(opening, float(np.asarray(params.stroke)) / 2, reach)
    qpos[:, list(scene.finger_qpos_adr)] = start[:, None]
    act = np.repeat(start[:, None], scene.model.na, axis=1)
    return qpos, act, opening / 2 - reach


def initial_qpos(scene: scene_lib.Scene, perturbations: jax.Array) -> jax.Array:
    """Initial qpos for each perturbation, (P, nq): part displaced, hand at its start height
    (`scene.approach_height_m` above the grasp height), jaws open."""
    p = jnp.asarray(perturbations, jnp.float32)
    base = jnp.asarray(scene.model.qpos0, jnp.float32)
    half = p[:, 2] / 2
    quat = jnp.stack([jnp.cos(half), jnp.zeros_like(half), jnp.zeros_like(half), jnp.sin(half)], -1)
    pos = jnp.stack([p[:, 0], p[:, 1], jnp.full_like(half, scene.part_rest_z_m)], -1)
    a = scene.part_qpos_adr
    q = jnp.broadcast_to(base, (p.shape[0], base.shape[0]))
    q = q.at[:, a : a + 3].set(pos).at[:, a + 3 : a + 7].set(quat)
    return q.at[:, scene.lift_qpos_adr].set(scene.approach_height_m)


_initial_qpos_host = host_jit(initial_qpos, static_argnums=0)  # the C engine's path
_part_reach_host = host_jit(part_reach, static_argnums=0)


# ---------------------------------------------------------------------------------------------
# Engines


def phase_ends(task: TaskSpec) -> tuple[int, int, int]:
    na, nc, nl, nh = phase_steps(task)
    return na + nc - 1, na + nc + nl - 1, na + nc + nl + nh - 1


def hold_window_steps(task: TaskSpec) -> tuple[int, int]:
    """First and last step (inclusive) of the hold window: the hold phase's last HOLD_WINDOW."""
    na, nc, nl, nh = phase_steps(task)
    last = na + nc + nl + nh - 1
    return last - max(1, int(round(HOLD_WINDOW * nh))) + 1, last


def _hold_motion_np(state: np.ndarray, model: mujoco.MjModel, scene, task) -> np.ndarray:
    """`Snapshots.hold_motion` from full C states (n, T, nstate) (FULLPHYSICS layout)."""
    first, last = hold_window_steps(task)
    qpos_off = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME)
    q = state[:, first : last + 1, qpos_off : qpos_off + model.nq]
    pose = np.asarray(in_hand_host(scene, task, q.astype(np.float32)), np.float64)
    jaw = q[..., scene.finger_qpos_adr[0]]
    span = lambda x: x.max(1) - x.min(1)  # noqa: E731
    yaw = np.unwrap(pose[..., 2], axis=1)
    return np.stack([span(pose[..., [0, 1, 3]]).max(-1), span(yaw), span(jaw)], -1)


# MuJoCo's C warnings (mju_warning) go to one process-wide handler. By default it prints them to
# stdout and appends them to MUJOCO_LOG.TXT in the working directory. While a `c_warnings` block
# is open, every block open at that time collects them instead (in any thread, the rollout
# pool's included).
_c_sinks: list[list[str]] = []
_c_lock = threading.Lock()
_rollout_lock = threading.Lock()
_c_previous: list[Any] = []
# A blow-up: C MuJoCo resets that rollout to the model's initial state and goes on, so its final
# time is short and `classify` reports it as Status.SIM_FAILURE.
_UNSTABLE = re.compile(
    r"^Nan, Inf or huge value in Q(POS|VEL|ACC) at DOF \d+\. The simulation is unstable\."
)


def _on_c_warning(message: str) -> None:
    for sink in list(_c_sinks):
        sink.append(message)


@contextlib.contextmanager
def c_warnings() -> Iterator[list[str]]:
    """Collect MuJoCo's C warnings raised inside the block (from any thread) into the yielded
    list instead of printing them and appending them to MUJOCO_LOG.TXT; the previous handler is
    restored when the last open block closes."""
    sink: list[str] = []
    with _c_lock:
        if not _c_sinks:
            _c_previous[:] = [mujoco.get_mju_user_warning()]
            mujoco.set_mju_user_warning(_on_c_warning)
        _c_sinks.append(sink)
    try:
        yield sink
    finally:
        with _c_lock:
            _c_sinks[:] = [s for s in _c_sinks if s is not sink]
            if not _c_sinks:
                mujoco.set_mju_user_warning(_c_previous[0])


def _raise_c_warnings(messages: list[str]) -> int:
    """Blow-ups are counted (they are SIM_FAILUREs in `classify`); any other C warning (e.g. a
    full contact or constraint buffer, which would change the physics without a failure) is
    raised once per kind as a RuntimeWarning with its count. Returns the number of blow-ups."""
    unstable = 0
    other: dict[str, int] = {}
    for msg in messages:
        if _UNSTABLE.match(msg):
            unstable += 1
        else:
            kind = re.sub(r" Time = [-+0-9.eE]+\.?$", "", msg.strip())
            other[kind] = other.get(kind, 0) + 1
    for kind, count in other.items():
        warnings.warn(
            f"C MuJoCo warned {count} time(s) during the rollouts: {kind}",
            RuntimeWarning,
            stacklevel=3,
        )
    return unstable


def simulate_c(
    scene: scene_lib.Scene,
    task: TaskSpec,
    params: geometry.FingerParams,
    perturbations: np.ndarray,
    *,
    num_threads: int = 0,
    chunk: int = 1024,
    progress: Callable[[int], None] | None = None,
) -> Snapshots:
    """C MuJoCo engine: `mujoco.rollout` over designs x perturbations on all CPU cores.

    Args:
      scene: the Scene.
      task: the task (schedule, solver settings).
      params: FingerParams with leading axis (D,) (host arrays).
      perturbations: (P, 3) or (D, P, 3) [dx_m, dy_m, dtheta_rad].
      num_threads: threads; 0 = all cores.
      chunk: rollouts per `mujoco.rollout` call (bounds the state buffer's memory).
      progress: called with the number of rollouts finished after each chunk.

    Returns:
      Snapshots with leading shape (D, P), numpy float64. A rollout that blows up is reset by
      C MuJoCo (a short `time_hold`: a SIM_FAILURE in `classify`); its warning is not printed
      (`c_warnings`), and any other C warning is raised as a RuntimeWarning.
    """
    from mujoco import rollout  # heavy: lazy

    params = jax.tree_util.tree_map(np.asarray, params)
    num_designs = int(np.shape(params.length)[0])
    perts = np.asarray(perturbations, np.float64)
    if perts.ndim == 2:
        perts = np.broadcast_to(perts, (num_designs,) + perts.shape)
    num_perts = perts.shape[1]
    models = [
        scene_lib.apply_design_c(scene, jax.tree_util.tree_map(lambda x, i=i: x[i], params))
        for i in range(num_designs)
    ]
    nthread = num_threads or os.cpu_count() or 1
    m0 = scene.model
    datas = [mujoco.MjData(m0) for _ in range(nthread)]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(m0, spec)
    qpos_off = mujoco.mj_stateSize(m0, mujoco.mjtState.mjSTATE_TIME)
    qvel_off = qpos_off + m0.nq
    d = datas[0]
    init = np.empty((num_designs * num_perts, nstate))
    clearance = np.empty(num_designs * num_perts)
    for k in range(num_designs):
        one = jax.tree_util.tree_map(lambda x, k=k: x[k], params)
        qpos0, act0, clearance[k * num_perts : (k + 1) * num_perts] = start_state(
            scene, one, perts[k]
        )
        for i, (q, act) in enumerate(zip(qpos0, act0, strict=True)):
            mujoco.mj_resetData(m0, d)
            d.qpos[:] = q
            d.act[:] = act
            mujoco.mj_getState(m0, d, init[k * num_perts + i], spec)
    ctrl = control_schedule(task).astype(np.float64)[None]
    ends = phase_ends(task)
    total = num_designs * num_perts
    out = np.empty((total, 3, m0.nq))
    qvel = np.empty((total, m0.nv))
    times = np.empty(total)
    motion = np.empty((total, 3))
    # one simulate_c at a time: `mujoco.rollout`'s persistent thread pool is shared by the
    # process and crashed when two threads rolled out at once (the workflow's Fig. 1 beside
    # the C engine's final evaluation); the warnings collected are then this call's own
    with _rollout_lock, c_warnings() as messages:
        for start in range(0, total, chunk):
            stop = min(total, start + chunk)
            mlist = [models[i // num_perts] for i in range(start, stop)]
            state, _ = rollout.rollout(mlist, datas, init[start:stop], ctrl, persistent_pool=True)
            for k, e in enumerate(ends):
                out[start:stop, k] = state[:, e, qpos_off : qpos_off + m0.nq]
            qvel[start:stop] = state[:, ends[-1], qvel_off : qvel_off + m0.nv]
            times[start:stop] = state[:, ends[-1], 0]
            motion[start:stop] = _hold_motion_np(state, m0, scene, task)
            if progress is not None:
                progress(stop - start)
    _raise_c_warnings(messages)
    shape = (num_designs, num_perts)
    return Snapshots(
        qpos_close=out[:, 0].reshape(shape + (-1,)),
        qpos_lift=out[:, 1].reshape(shape + (-1,)),
        qpos_hold=out[:, 2].reshape(shape + (-1,)),
        qvel_hold=qvel.reshape(shape + (-1,)),
        time_hold=times.reshape(shape),
        hold_motion=motion.reshape(shape + (3,)),
        jaw_clearance=clearance.reshape(shape),
    )


# naconmax per rollout for MJX-Warp: one pool shared by all worlds (12.6 used on average by
# 32768 default-design rollouts; no overflow in a 30-generation default-task run)
WARP_CONTACTS_PER_WORLD = 32
# constraint rows per rollout for MJX-Warp: 128 overflowed for designs the optimizer explores
# (the default design needs at most 55, 67 in C MuJoCo)
WARP_NJMAX = 256


def put_model(model: mujoco.MjModel, impl: str, device: Any = None) -> Any:
    """`mjx.put_model` for the given implementation. For MuJoCo Warp, solver and line-search
    iteration caps reached are not printed: the caps (`opt.iterations`, `opt.ls_iterations`) are
    deliberate settings, as in C MuJoCo, which counts them silently. Buffer overflows (contacts,
    constraint rows) still print."""
    from mujoco import mjx  # heavy: lazy

    mx = mjx.put_model(model, impl=impl, device=device)
    if impl == "warp":
        ow = mx.opt._impl
        warn = int(ow.warn_overflow & warp_warn_mask())
        mx = mx.replace(opt=mx.opt.replace(_impl=ow.replace(warn_overflow=warn)))
    return mx


def warp_warn_mask() -> int:
    """MuJoCo Warp's `opt.warn_overflow` bits kept by `put_model`: all but the solver's
    iteration caps."""
    from mujoco.mjx.third_party.mujoco_warp import OverflowType as O  # noqa: N814  # heavy: lazy

    return int(~(O.ITERATIONS | O.LS_ITERATIONS))


WARP_GRAPH_CACHE = 4


def limit_warp_graph_cache(limit: int = WARP_GRAPH_CACHE) -> int:
    """Keep at most `limit` CUDA graphs per MJX-Warp FFI call (Warp's default is 32).

    Warp captures one CUDA graph per set of buffer addresses that XLA passes to the call and
    keeps up to 32 of them; each graph holds the scratch memory that its step allocated while
    it was captured (the convex-collision buffers of one step: 4.5 GB for 32768 worlds at 64
    contacts per world). With the default cache, the default task's optimization on one H100
    ran out of GPU memory at generation 12 (Warp gets what JAX's preallocation leaves); with 4
    it ran all 30 generations at the same seconds per generation (in a run that also had half
    the constraint rows, since found too few). An evicted graph is captured again if its
    addresses recur. Applies to the FFI calls traced so far (call it after tracing a rollout;
    `simulate_mjx` does).

    Returns:
      the number of FFI calls limited.
    """
    from mujoco.mjx.warp import ffi  # heavy: lazy

    registry = getattr(ffi, "_JAX_CALLABLE_VARIADIC_TUPLE_REGISTRY", {})
    for call in registry.values():
        if call.graph_cache_max is None or call.graph_cache_max > limit:
            call.graph_cache_max = limit
    return len(registry)


def make_template_data(model: mujoco.MjModel, impl: str, num_rollouts: int) -> Any:
    """An unbatched mjx.Data to start every rollout from (None for the JAX implementation, where
    each rollout makes its own). MJX-Warp sizes contact buffers over all worlds at once and
    builds its data from the C MjModel."""
    if impl != "warp":
        return None
    from mujoco import mjx  # heavy: lazy

    return mjx.make_data(
        model, impl="warp", naconmax=WARP_CONTACTS_PER_WORLD * num_rollouts, njmax=WARP_NJMAX
    )


def simulate_mjx(
    mx: Any,
    in_axes: Any,
    scene: scene_lib.Scene,
    task: TaskSpec,
    perturbations: jax.Array,
    *,
    data: Any = None,
    flat_worlds: bool | None = None,
) -> Snapshots:
    """MJX engine: pure function; vmapped over designs (model axis) x perturbations.

    Args:
      mx: a design-batched mjx.Model (`scene.apply_designs_mjx`), batch axis (D,).
      in_axes: its in_axes pytree.
      scene: the Scene (static indices).
      task: the task (static: schedule and phases).
      perturbations: (P, 3) shared by all designs, or (D, P, 3).
      data: optional template mjx.Data (`make_template_data`; required for impl="warp").
      flat_worlds: vmap once over D * P worlds with the design fields repeated per world
        (`flatten_worlds`) instead of designs x perturbations; None picks what the model's
        implementation needs (flat for MuJoCo Warp). Both give the same rollouts.

    Returns:
      Snapshots with leading shape (D, P), float32. On MuJoCo Warp, a rollout that overflowed
      a contact or constraint buffer has NaN `qvel_hold` (a SIM_FAILURE in `classify`). Jit at
      the caller.
    """
    from mujoco import mjx  # heavy: lazy

    ctrl = jnp.asarray(control_schedule(task))
    ends = jnp.asarray(phase_ends(task), jnp.int32)
    perts = jnp.asarray(perturbations, jnp.float32)

    left, right = scene.finger_qpos_adr
    right_body, joint = scene.finger_body_ids[1], scene.finger_joint_ids[0]
    window_start = hold_window_steps(task)[0]

    def one(m, pert):
        qpos0 = initial_qpos(scene, pert[None])[0]
        # the design's opening and stroke, from its (batched) model fields
        reach = part_reach(scene, pert[None])[0]
        clearance = m.body_pos[right_body, 0] - reach  # the design's opening / 2 - reach
        start = jaw_start_m(2 * m.body_pos[right_body, 0], m.jnt_range[joint, 1], reach)
        qpos0 = qpos0.at[left].set(start).at[right].set(start)
        d = mjx.make_data(m) if data is None else data
        d = d.replace(qpos=qpos0, act=jnp.full_like(d.act, start))
        snaps0 = jnp.zeros((3,) + qpos0.shape, qpos0.dtype)
        # hold window: the lowest and highest [x, y, z in the hand, yaw since the window's
        # start, jaw] seen, and the yaw at the window's start
        window0 = (
            jnp.full((5,), jnp.inf, qpos0.dtype),
            jnp.full((5,), -jnp.inf, qpos0.dtype),
            jnp.zeros((), qpos0.dtype),
        )

        # One scan over the whole schedule (one compiled step); the phase-end states and the
        # hold window's extremes are kept in the carry rather than stacked per step, so memory
        # stays O(batch).
        def step(carry, xs):
            d, snaps, (lo, hi, yaw0) = carry
            t, u = xs
            d = mjx.step(m, d.replace(ctrl=u))
            snaps = jnp.where((t == ends)[:, None], d.qpos[None], snaps)
            pose = _in_hand(scene, task, d.qpos)  # [x, y, yaw, z in the hand]
            yaw0 = jnp.where(t == window_start, pose[2], yaw0)
            now = jnp.stack([pose[0], pose[1], pose[3], _wrap(pose[2] - yaw0), d.qpos[left]])
            inside = t >= window_start
            lo = jnp.where(inside, jnp.minimum(lo, now), lo)
            hi = jnp.where(inside, jnp.maximum(hi, now), hi)
            return (d, snaps, (lo, hi, yaw0)), None

        steps = jnp.arange(ctrl.shape[0], dtype=jnp.int32)
        (d, snaps, (lo, hi, _)), _ = jax.lax.scan(step, (d, snaps0, window0), (steps, ctrl))
        span = hi - lo
        hold_motion = jnp.stack([span[:3].max(), span[3], span[4]])
        qvel = d.qvel
        if _is_warp(m):
            # MuJoCo Warp drops the contacts or constraint rows that do not fit its buffers
            # (and prints so); its per-world overflow flags stay set for the rest of the
            # rollout. Such a rollout is not valid physics: NaN velocities make it a
            # SIM_FAILURE in `classify`.
            lost = (d._impl.overflow & _warp_lost_physics()) != 0
            qvel = jnp.where(lost, jnp.nan, qvel)
        return Snapshots(snaps[0], snaps[1], snaps[2], qvel, d.time, hold_motion, clearance)

    def per_design(m, p):
        return jax.vmap(one, in_axes=(None, 0))(m, p)

    if _is_warp(mx) if flat_worlds is None else flat_worlds:
        # MuJoCo Warp flattens nested vmaps into one world axis and reads a batched model field
        # of world w at index w % len(field): designs (D,) x perturbations (P,) would pair world
        # d * P + p with design (d * P + p) % D. One vmap over flat worlds with the design
        # fields repeated per world maps each world to its own design.
        fm, flat_perts, shape = flatten_worlds(mx, in_axes, perts)
        with jax.named_scope("rollout"):
            snaps = jax.vmap(one, in_axes=(in_axes, 0))(fm, flat_perts)
        if _is_warp(mx):
            limit_warp_graph_cache()
        return jax.tree_util.tree_map(lambda x: x.reshape(shape + x.shape[1:]), snaps)

    pert_axis = 0 if perts.ndim == 3 else None
    with jax.named_scope("rollout"):
        return jax.vmap(per_design, in_axes=(in_axes, pert_axis))(mx, perts)


def designs_per_call(num_designs: int, num_perturbations: int, max_worlds: int) -> int:
    """Designs per MJX rollout call: all of them, or whole designs in the fewest calls of at
    most `max_worlds` worlds (at least one design per call; 0 = no limit), spread evenly over
    those calls so that the last one carries as little padding as possible."""
    if max_worlds <= 0 or num_designs * num_perturbations <= max_worlds:
        return num_designs
    fit = max(1, max_worlds // max(num_perturbations, 1))  # < num_designs here
    calls = -(-num_designs // fit)
    return -(-num_designs // calls)


def simulate_designs_mjx(
    mx: Any,
    scene: scene_lib.Scene,
    task: TaskSpec,
    params: geometry.FingerParams,
    perturbations: jax.Array,
    *,
    impl: str,
    max_worlds: int = 0,
) -> Snapshots:
    """MJX rollouts of finger designs `params` (D,): `apply_designs_mjx` + `simulate_mjx`, in
    sequential chunks of whole designs when D x P exceeds `max_worlds` (`engine.max_worlds`).

    A chunked batch gives each design the same rollouts as one call (up to float reordering);
    it bounds the GPU memory (buffers scale with the worlds of one call) and runs the chunks
    one after another in one `lax.map`, so the caller's jit still compiles once. The last chunk
    is padded with copies of the last design, whose rollouts are dropped.

    Args:
      mx: the scene's unbatched mjx.Model (`put_model`).
      scene, task: the scene and task (static).
      params: FingerParams with leading axis (D,).
      perturbations: (D, P, 3) per-design perturbations, or (P, 3) shared.
      impl: the MJX implementation of `mx` ("jax" or "warp").
      max_worlds: worlds per call; 0 = no limit.

    Returns:
      Snapshots with leading shape (D, P). Jit at the caller.
    """
    perts = jnp.asarray(perturbations, jnp.float32)
    num_designs = int(jnp.shape(params.length)[0])
    if perts.ndim == 2:
        perts = jnp.broadcast_to(perts, (num_designs,) + perts.shape)
    num_perts = perts.shape[1]
    per_call = designs_per_call(num_designs, num_perts, max_worlds)

    def run(finger, pp):
        bm, axes = scene_lib.apply_designs_mjx(mx, scene, finger)
        data = make_template_data(scene.model, impl, jnp.shape(finger.length)[0] * num_perts)
        return simulate_mjx(bm, axes, scene, task, pp, data=data)

    if per_call >= num_designs:
        return run(params, perts)
    chunks = -(-num_designs // per_call)
    pad = chunks * per_call - num_designs

    def split(x):
        x = jnp.asarray(x)
        x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]) if pad else x
        return x.reshape((chunks, per_call) + x.shape[1:])

    finger_c = jax.tree_util.tree_map(split, params)
    snaps = jax.lax.map(lambda args: run(*args), (finger_c, split(perts)))
    return jax.tree_util.tree_map(
        lambda x: x.reshape((chunks * per_call,) + x.shape[2:])[:num_designs], snaps
    )


def _warp_lost_physics() -> int:
    """MuJoCo Warp's overflow bits that mean contacts or constraints were dropped (not the
    solver's iteration caps, which C MuJoCo also applies)."""
    from mujoco.mjx.third_party.mujoco_warp import OverflowType as O  # noqa: N814  # heavy: lazy

    return int(O.NEFC | O.NJMAX_NNZ | O.BROADPHASE | O.NARROWPHASE | O.CCD | O.NVMAX)


def _is_warp(mx: Any) -> bool:
    impl = getattr(mx, "impl", None)
    return getattr(impl, "value", impl) == "warp"


def num_designs(mx: Any, in_axes: Any) -> int:
    """The design batch size of a design-batched mjx.Model (`scene.apply_designs_mjx`)."""
    sizes = set(
        jax.tree.leaves(map_prefix(lambda ax, x: None if ax is None else x.shape[0], in_axes, mx))
    )
    if len(sizes) != 1:
        raise ValueError(f"the model's batched fields need one design count, got {sorted(sizes)}")
    return sizes.pop()


def flatten_worlds(mx: Any, in_axes: Any, perturbations: jax.Array) -> tuple[Any, jax.Array, tuple]:
    """Designs (D,) x perturbations (D, P, 3) or (P, 3) as D * P flat worlds, design-major.

    Returns:
      (model, perts, (D, P)): world w = d * P + p has design d's batched fields (repeated along
      axis 0, same in_axes) and perturbation perts[w] (D * P, 3).
    """
    d = num_designs(mx, in_axes)
    perts = jnp.asarray(perturbations, jnp.float32)
    if perts.ndim == 2:
        perts = jnp.broadcast_to(perts, (d,) + perts.shape)
    if perts.shape[0] != d:
        raise ValueError(f"perturbations have {perts.shape[0]} designs, the model has {d}")
    p = perts.shape[1]
    fm = map_prefix(lambda ax, x: x if ax is None else jnp.repeat(x, p, axis=0), in_axes, mx)
    return fm, perts.reshape(d * p, 3), (d, p)


# ---------------------------------------------------------------------------------------------
# Outcomes and metrics


def _yaw(quat: jax.Array) -> jax.Array:
    w, x, y, z = (quat[..., i] for i in range(4))
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _tilt(quat: jax.Array) -> jax.Array:
    x, y = quat[..., 1], quat[..., 2]
    return jnp.arccos(jnp.clip(1 - 2 * (x * x + y * y), -1.0, 1.0))


def _wrap(a: jax.Array) -> jax.Array:
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def yaw_period_rad(spec: PartSpec) -> float:
    """The turn about the vertical that maps the part onto itself (`part.symmetry`): 2 pi for
    "none", 2 pi / N for "n-fold", 0 for "axial" (every turn: the yaw is not checked)."""
    if spec.symmetry == "axial":
        return 0.0
    if spec.symmetry == "n-fold":
        return 2.0 * math.pi / spec.symmetry_order
    return 2.0 * math.pi


def _yaw_error(e: jax.Array, period: float) -> jax.Array:
    """A yaw difference reduced to the part's symmetry: wrapped to [-pi, pi] without one,
    to [-period/2, period/2] for an n-fold part, and 0 for an axial part."""
    if period == 0.0:
        return jnp.zeros_like(e)
    if period == 2.0 * math.pi:
        return _wrap(e)
    return e - period * jnp.round(e / period)


def _in_hand(scene: scene_lib.Scene, task: TaskSpec, qpos: jax.Array) -> jax.Array:
    a = scene.part_qpos_adr
    pos, quat = qpos[..., a : a + 3], qpos[..., a + 3 : a + 7]
    hand_z = task.sim.tip_clearance_mm * 1e-3 + qpos[..., scene.lift_qpos_adr]
    return jnp.stack([pos[..., 0], pos[..., 1], _yaw(quat), pos[..., 2] - hand_z], -1)


# [x, y, yaw, z - hand z] of host-side qpos: the C engine's hold window, `mjxgrip align`'s table
in_hand_host = host_jit(_in_hand, static_argnums=(0, 1))


def _finite_part_position(scene: scene_lib.Scene, qpos: jax.Array) -> jax.Array:
    a = scene.part_qpos_adr
    return jnp.where(jnp.isfinite(qpos[..., a : a + 3]), qpos[..., a : a + 3], 1e3)


def sim_failure_kinds(
    scene: scene_lib.Scene, task: TaskSpec, snaps: Snapshots
) -> dict[str, jax.Array]:
    """Why rollouts are simulation failures: boolean (D, P) per kind (they overlap; `classify`
    calls a rollout a SIM_FAILURE when any is true). Pure jnp; numpy inputs work too.

    Kinds: "non_finite" (NaN or Inf in a snapshot), "c_reset" (C MuJoCo reset an unstable
    rollout: its simulated time is short), "fast" (the part or a joint faster than 5 m/s or
    rad/s at the end of the hold), "thrown" (the part more than 0.2 m from the hand's axis),
    "launched" (the part more than 5 cm above the hand).
    """
    qpos = [jnp.asarray(x, jnp.float32) for x in snaps[:3]]
    qvel_h = jnp.asarray(snaps.qvel_hold, jnp.float32)
    finite = jnp.all(jnp.isfinite(qvel_h), -1)
    for q in qpos:
        finite &= jnp.all(jnp.isfinite(q), -1)
    part_h = _finite_part_position(scene, qpos[2])
    dt = task.sim.timestep_s
    expected_t = phase_ends(task)[-1] * dt + dt
    return {
        "non_finite": ~finite,
        "c_reset": jnp.abs(jnp.asarray(snaps.time_hold, jnp.float32) - expected_t) > 0.5 * dt,
        "fast": jnp.max(jnp.abs(jnp.where(jnp.isfinite(qvel_h), qvel_h, 1e3)), -1) > 5.0,
        "thrown": jnp.linalg.norm(part_h[..., :2], axis=-1) > 0.2,
        "launched": _in_hand(scene, task, qpos[2])[..., 3] > 0.05,
    }


def classify(
    scene: scene_lib.Scene,
    task: TaskSpec,
    snaps: Snapshots,
    stroke: jax.Array,
    nominal: int | None = 0,
) -> Outcomes:
    """Outcome of each rollout from engine snapshots (pure jnp; numpy inputs work too).

    Args:
      scene, task: the scene and task.
      snaps: Snapshots with leading shape (D, P).
      stroke: (D,) finger stroke in metres (a fully closed jaw has moved stroke/2).
      nominal: index along P of the unperturbed grasp whose in-hand pose is the *expected* one;
        None compares against the hand centre with zero yaw instead.

    The yaw error is taken modulo the part's symmetry (`part.symmetry`, `yaw_period_rad`; an
    axial part has none); the tilt (`align.tol_tilt_deg`) and the height in the hand
    (`align.tol_z_mm`) are checked in every case. Statuses: see `Status`; slip is judged over
    the lift and the hold in x, y, z and yaw (the `align` tolerances), settling over the hold
    window (`Snapshots.hold_motion`), an approach collision from `Snapshots.jaw_clearance`.

    Returns:
      Outcomes with leading shape (D, P).
    """
    qpos_c, qpos_l, qpos_h = (jnp.asarray(x, jnp.float32) for x in snaps[:3])
    a = scene.part_qpos_adr
    al = task.align
    lift = task.sim.lift_mm * 1e-3
    part_l = _finite_part_position(scene, qpos_l)
    part_h = _finite_part_position(scene, qpos_h)
    pose_c = _in_hand(scene, task, qpos_c)
    pose_h = _in_hand(scene, task, qpos_h)
    kinds = sim_failure_kinds(scene, task, snaps)
    finite = ~kinds["non_finite"]
    failed = functools.reduce(jnp.logical_or, kinds.values())
    lifted = part_l[..., 2] - scene.part_rest_z_m > 0.5 * lift  # rose with the hand
    held = part_h[..., 2] - scene.part_rest_z_m > 0.5 * lift  # still up at the end
    jaw = qpos_c[..., scene.finger_qpos_adr[0]]
    blocked = jaw < jnp.asarray(stroke, jnp.float32)[..., None] / 2 - 5e-4
    # slip: the in-hand pose at the end of the hold against the end of the close (before the
    # lift), in x, y, z and yaw, each against its tolerance
    moved = jnp.abs(pose_h - pose_c)
    moved = moved.at[..., 2].set(jnp.abs(_wrap(pose_h[..., 2] - pose_c[..., 2])))
    slip_tol = jnp.array(
        [al.tol_x_mm * 1e-3, al.tol_y_mm * 1e-3, math.radians(al.tol_theta_deg), al.tol_z_mm * 1e-3]
    )
    slip = jnp.any(moved > slip_tol, -1)
    if snaps.hold_motion is not None:
        mo = jnp.asarray(snaps.hold_motion, jnp.float32)
        unsettled = (
            (mo[..., 0] > SETTLED_TRAVEL_M)
            | (mo[..., 1] > SETTLED_TURN_RAD)
            | (mo[..., 2] > SETTLED_JAW_TRAVEL_M)
        )
    else:
        unsettled = jnp.zeros_like(slip)
    if snaps.jaw_clearance is not None:
        collide = jnp.asarray(snaps.jaw_clearance, jnp.float32) < 0
    else:
        collide = jnp.zeros_like(slip)
    status = jnp.select(
        [failed, collide, held & slip, held & unsettled, held, lifted, blocked],
        [
            Status.SIM_FAILURE,
            Status.APPROACH_COLLISION,
            Status.SLIPPED,
            Status.UNSETTLED,
            Status.SUCCESS,
            Status.DROPPED,
            Status.NOT_LIFTED,
        ],
        Status.MISSED,
    ).astype(jnp.int32)
    quat_h = qpos_h[..., a + 3 : a + 7]
    in_hand = pose_h[..., :3]
    z_hand = pose_h[..., 3]
    tilt = _tilt(quat_h)
    if nominal is None:
        ref = jnp.zeros_like(in_hand)
        ref_tilt = jnp.zeros_like(tilt)
        ref_z = jnp.zeros_like(z_hand)
        ref_ok = jnp.ones(status.shape[:-1], bool)
    else:
        ref = in_hand[..., nominal : nominal + 1, :]
        ref_tilt = tilt[..., nominal : nominal + 1]
        ref_z = z_hand[..., nominal : nominal + 1]
        ref_ok = status[..., nominal] == Status.SUCCESS
    err = in_hand - ref
    # the yaw modulo the part's symmetry (part.symmetry); the tilt below is checked regardless
    err = err.at[..., 2].set(_yaw_error(err[..., 2], yaw_period_rad(task.part)))
    tilt_err = jnp.abs(tilt - ref_tilt)
    err_z = z_hand - ref_z if nominal is not None else jnp.zeros_like(z_hand)
    tol = jnp.array([al.tol_x_mm * 1e-3, al.tol_y_mm * 1e-3, math.radians(al.tol_theta_deg)])
    within = jnp.all(jnp.abs(err) <= tol, -1)
    within &= (tilt_err <= math.radians(al.tol_tilt_deg)) & (jnp.abs(err_z) <= al.tol_z_mm * 1e-3)
    aligned = (status == Status.SUCCESS) & within & ref_ok[..., None]
    err = jnp.where(finite[..., None], err, jnp.nan)
    err_z = jnp.where(finite, err_z, jnp.nan)
    return Outcomes(status, err, tilt_err, aligned, in_hand, err_z)


def classify_host(
    scene: scene_lib.Scene,
    task: TaskSpec,
    snaps: Snapshots,
    stroke: Any,
    nominal: int | None = 0,
) -> Outcomes:
    """`classify` for host-side snapshots (e.g. `simulate_c`'s): jitted once per scene, task
    and shape on the CPU device, returns numpy Outcomes."""
    return _classify_host(scene, task, snaps, np.asarray(stroke, np.float32), nominal)


_classify_host = host_jit(classify, static_argnums=(0, 1, 4))


def alignment_metrics(
    outcomes: Outcomes,
    perturbations: jax.Array,
    mask: jax.Array | None = None,
    *,
    ignore_yaw: bool = False,
) -> AlignMetrics:
    """Success and alignment rates and the variance-alignment index per design.

    The variance-alignment index counts every grasp: A = f_aligned * A_aligned, where f_aligned
    is the fraction of all counted grasps that ended aligned (`Outcomes.aligned`: a success
    within the `align.tol_*` tolerances) and A_aligned = mean over position and angle of
    max(0, 1 - sigma / sigma_exp) over the aligned grasps. sigma_pos / sigma_ang: the per-axis
    std of the final in-hand error (mean of x, y) / of the yaw error (modulo the part's
    symmetry, as `classify` reports it) over those grasps; sigma_exp: the std of the input
    perturbations on the same axes over all counted grasps (for a uniform input of half-width
    s this is 2s/sqrt(12), the BACKGROUND.md formula).

    Why this form: the framework's index took sigma over the successful grasps only, so a grasp
    that slipped, dropped or failed was left out and raised nothing but also cost nothing (A =
    1.00 with half the grasps misaligned, all of them "slipped"). A variance taken over
    misaligned poses cannot fix that, since a misaligned pose near the mean lowers sigma. Here a
    grasp that does not end aligned, whatever its status, only lowers f_aligned and leaves
    A_aligned as it was, so it can never raise A. 0 <= A <= 1, and A = 1 exactly when every
    grasp ends aligned (so succeeded) with the same final in-hand pose. Fewer than two aligned
    grasps give A = 0.

    Args:
      outcomes: Outcomes with leading shape (D, P).
      perturbations: (P, 3) or (D, P, 3).
      mask: optional (D, P) or (P,) bool of rollouts to count (e.g. excluding the nominal one).
      ignore_yaw: the part is axially symmetric (`part.symmetry = "axial"`): its yaw is not a
        pose to align, and A_aligned is the position term alone.
    """
    ok = outcomes.status == Status.SUCCESS
    valid = jnp.ones_like(ok) if mask is None else jnp.broadcast_to(mask, ok.shape)
    n = jnp.maximum(valid.sum(-1), 1)
    success = (ok & valid).sum(-1) / n
    good = outcomes.aligned & ok & valid
    aligned = good.sum(-1) / n
    w = good.astype(jnp.float32)
    nw = jnp.maximum(w.sum(-1, keepdims=True), 1.0)
    # the error vs the nominal grasp (yaw wrapped, modulo the symmetry): its std is the in-hand
    # pose's, and an aligned error is finite
    x = jnp.where(w[..., None] > 0, outcomes.error, 0.0)
    mean = (x * w[..., None]).sum(-2, keepdims=True) / nw[..., None]
    dev = jnp.where(w[..., None] > 0, x - mean, 0.0)
    std = jnp.sqrt((dev**2 * w[..., None]).sum(-2) / nw)
    p = jnp.broadcast_to(jnp.asarray(perturbations, jnp.float32), outcomes.in_hand.shape)
    vmask = valid[..., None].astype(jnp.float32)
    pm = (p * vmask).sum(-2, keepdims=True) / n[..., None, None]
    pstd = jnp.sqrt((((p - pm) * vmask) ** 2).sum(-2) / n[..., None])
    sig_pos = std[..., :2].mean(-1)
    sig_ang = std[..., 2]
    exp_pos = jnp.maximum(pstd[..., :2].mean(-1), 1e-9)
    exp_ang = jnp.maximum(pstd[..., 2], 1e-9)
    term_pos = jnp.maximum(0.0, 1 - sig_pos / exp_pos)
    term_ang = jnp.maximum(0.0, 1 - sig_ang / exp_ang)
    within = term_pos if ignore_yaw else 0.5 * (term_pos + term_ang)
    idx = jnp.where(w.sum(-1) > 1, aligned * within, 0.0)
    return AlignMetrics(success, aligned, idx, sig_pos, sig_ang)


def _box_priority(shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The static ranking of every centred box of a grid of `shape` (`capability_box`).

    Box (a, b, c) spans (2a+1) x (2b+1) x (2c+1) cells; its normalized half-width along an axis
    of n > 1 steps is (a + 1/2) / (n - 1) (each cell counts its own half-step; the grid spans
    n - 1 steps). The keys, compared exactly in integers (a common denominator):
      1. the normalized volume, the product of the normalized half-widths;
      2. the smallest normalized half-width (the most evenly shaped box);
      3. the normalized half-widths along dx, then dy, then dtheta (a fixed axis order).
    An axis of one step has only a = 0 and counts neither in the volume nor in the minimum. The
    keys of two different boxes never all agree, so the order is total.

    Returns:
      (rank (cx+1, cy+1, ct+1) int32, 0 the lowest priority and K-1 the highest, K the number of
      boxes; volume key (cx+1, cy+1, ct+1) int32, equal exactly for boxes of equal normalized
      volume).
    """
    halves = [np.arange(n // 2 + 1) for n in shape]
    idx = np.meshgrid(*halves, indexing="ij")
    denom = math.lcm(*(2 * (n - 1) for n in shape if n > 1)) if max(shape) > 1 else 1
    widths, volume = [], np.ones(idx[0].shape, np.int64)
    for n, a in zip(shape, idx, strict=True):
        if n > 1:
            widths.append((2 * a + 1).astype(np.int64) * (denom // (2 * (n - 1))))
            volume = volume * (2 * a + 1)
        else:  # no extent: never the smallest, no tie-break of its own
            widths.append(np.full(a.shape, 2 * denom, np.int64))
    smallest = np.minimum(np.minimum(widths[0], widths[1]), widths[2])
    keys = [k.ravel() for k in (volume, smallest, *widths)]
    order = np.lexsort(keys[::-1])  # ascending, the first key primary
    rank = np.empty(order.size, np.int64)
    rank[order] = np.arange(order.size)
    return rank.reshape(volume.shape).astype(np.int32), volume.astype(np.int32)


def _box_feasible(aligned_grid: jax.Array) -> jax.Array:
    """(..., cx+1, cy+1, ct+1) bool: every grasp of centred box (a, b, c) ended aligned (a
    summed-volume table of the misaligned cells, pure jnp)."""
    g = jnp.asarray(aligned_grid)
    shape = g.shape[-3:]
    bad = (~g).astype(jnp.int32)
    s = jnp.cumsum(jnp.cumsum(jnp.cumsum(bad, -1), -2), -3)
    s = jnp.pad(s, [(0, 0)] * (g.ndim - 3) + [(1, 0), (1, 0), (1, 0)])
    cx, cy, ct = (n // 2 for n in shape)
    a = jnp.arange(cx + 1)[:, None, None]
    b = jnp.arange(cy + 1)[None, :, None]
    c = jnp.arange(ct + 1)[None, None, :]
    x0, x1, y0, y1, t0, t1 = cx - a, cx + a + 1, cy - b, cy + b + 1, ct - c, ct + c + 1

    def at(i, j, k):
        return s[..., i, j, k]

    count = (
        at(x1, y1, t1)
        - at(x0, y1, t1)
        - at(x1, y0, t1)
        - at(x1, y1, t0)
        + at(x0, y0, t1)
        + at(x0, y1, t0)
        + at(x1, y0, t0)
        - at(x0, y0, t0)
    )
    return count == 0


def _box_half_widths(spec: PerturbSpec, shape: tuple[int, int, int]) -> np.ndarray:
    """(cx+1, cy+1, ct+1, 3) float32: the reported half-widths a * step [m, m, rad] of each box."""
    step = lambda v: (v[1] - v[0]) if len(v) > 1 else 0.0  # noqa: E731
    axes = grid_axes(spec)
    idx = np.meshgrid(*(np.arange(n // 2 + 1) for n in shape), indexing="ij")
    return np.stack([i * step(v) for i, v in zip(idx, axes, strict=True)], -1).astype(np.float32)


def capability_box(aligned_grid: jax.Array, spec: PerturbSpec) -> jax.Array:
    """Largest centred box of the perturbation grid inside which every grasp ends aligned.

    Every box symmetric about the grid centre, (2a+1) x (2b+1) x (2c+1) cells, is checked with a
    summed-volume table (pure jnp, batched over leading axes). "Largest" maximizes the box volume
    normalized by the grid's ranges, each cell counting its own half-step (so a box that is thin
    along one axis still ranks by the other two). Ties of equal normalized volume (exact: the
    keys are compared in integers) go to the box with the largest smallest normalized
    half-width, then to the largest normalized half-width along dx, then dy, then dtheta; so the
    reported box is unique (`capability_box_ties` lists every box of the maximal volume). The
    reported half-widths are the largest *tested* perturbations inside the box, a * step: every
    simulated grasp within +-(a, b, c) steps ended aligned. A centre that is not aligned gives
    all zeros (as does the centre alone).

    Args:
      aligned_grid: (..., nx, ny, nt) bool.
      spec: the PerturbSpec of the grid (symmetric, odd steps).

    Returns:
      (..., 3) half-widths [dx_m, dy_m, dtheta_rad].
    """
    g = jnp.asarray(aligned_grid)
    shape = tuple(g.shape[-3:])
    rank, _ = _box_priority(shape)
    feasible = _box_feasible(g)
    score = jnp.where(feasible, jnp.asarray(rank), -1)
    flat = score.reshape(score.shape[:-3] + (-1,))
    best = jnp.argmax(flat, -1)
    ok = jnp.max(flat, -1) >= 0
    widths = jnp.asarray(_box_half_widths(spec, shape).reshape(-1, 3))
    return jnp.where(ok[..., None], widths[best], 0.0)


def capability_box_ties(aligned_grid: jax.Array, spec: PerturbSpec) -> tuple[jax.Array, jax.Array]:
    """Every maximal capability box: all centred boxes of the largest normalized volume whose
    grasps all ended aligned (pure jnp, batched over leading axes).

    Args:
      aligned_grid: (..., nx, ny, nt) bool.
      spec: the PerturbSpec of the grid (symmetric, odd steps).

    Returns:
      (half_widths (K, 3) [dx_m, dy_m, dtheta_rad] of all K centred boxes, in `capability_box`'s
      order of preference, best first; tied (..., K) bool, the boxes of the maximal volume). The
      first tied box is `capability_box`'s; none is tied when the centre is not aligned.
    """
    g = jnp.asarray(aligned_grid)
    shape = tuple(g.shape[-3:])
    rank, volume = _box_priority(shape)
    order = np.argsort(-rank.ravel(), kind="stable")
    feasible = _box_feasible(g).reshape(g.shape[:-3] + (-1,))[..., order]
    vol = jnp.asarray(volume.ravel()[order])
    best = jnp.max(jnp.where(feasible, vol, 0), -1, keepdims=True)
    tied = feasible & (vol == best)
    widths = jnp.asarray(_box_half_widths(spec, shape).reshape(-1, 3)[order])
    return widths, tied


def check_grid_centred(spec: PerturbSpec) -> None:
    """The capability box needs a grid centred on the nominal grasp (symmetric, odd steps)."""
    for name in ("x_mm", "y_mm", "theta_deg"):
        lo, hi, n = getattr(spec, name)
        if not (abs(lo + hi) < 1e-9 and int(n) % 2 == 1):
            raise ConfigError(
                f"perturb.{name} = {[lo, hi, n]!r}: the grid must be centred on the nominal grasp "
                "(min = -max and an odd number of steps)"
            )
