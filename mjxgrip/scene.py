"""Scene: MJCF for table, part and parallel gripper; a batch of finger designs applied to a model.

World frame: the table top is the plane z = 0; the gripper closes along world x; the nominal part
pose puts the part frame at the origin with its long axis along x.

The gripper: a `hand` body on a vertical slide joint (`lift`, position servo with gravity
compensation) carries two finger bodies on slide joints along their closing axes. Each jaw is a
servo like an electric parallel gripper's: a position loop of fixed gains (`JAW_KP`, `JAW_KV`)
follows a target (its actuator's activation, integrating the speed command) that runs closed at
`SimSpec.close_speed_mm_s`, with its force clamped to the design's `force` newtons. So every
design closes at the same speed and, once blocked, squeezes with exactly `force`; the gains, and
so the closing dynamics, do not depend on the force. A rollout starts the jaws just clear of the
displaced part (`grasp.jaw_start_m`). A joint equality couples the two jaws (rack and pinion), so
the jaws stay symmetric about the hand axis and a grasped part is centred between them.

Finger geometry is the fixed set of `geometry.NUM_FINGER_BOXES` boxes per finger (see
`mjxgrip.geometry.finger_boxes`). Everything that depends on the finger design lives in traced
`mjx.Model` fields (geom size/pos/quat/rbound/aabb, finger body positions, joint ranges and
actuator force ranges), so one compiled rollout serves a whole batch of designs.

Mesh fingers (`build_scene(task, finger_meshes=...)`, e.g. imprint fingers from
`build_imprint_scene`): each finger body carries one convex mesh geom per piece instead of the
boxes. Mesh shapes are static in MJX (one collision function per distinct mesh), so a mesh scene
holds exactly one finger shape: batch its rollouts over perturbations (and over jaw distance,
stroke and force, the only design fields it still takes), never over shapes.

Collision filtering (contype/conaffinity): table (1, 0), finger boxes (2, 0), part (0, 3): only
finger<->part and part<->table collide; finger<->table and finger<->finger never do. Friction per
pair: the finger and table geoms have a higher `priority` than the part, so MuJoCo takes each
contact's friction from the finger (`SimSpec.friction_finger`) or the table
(`SimSpec.friction_table`) alone instead of the larger of the two geoms' values.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjxgrip import geometry
from mjxgrip._jax import host_jit
from mjxgrip.config import JAW_SERVO_KP_N_M, JAW_SERVO_KV_N_S_M, ConfigError, FingerSpec, TaskSpec

__all__ = [
    "Scene",
    "build_scene",
    "build_imprint_scene",
    "imprint_spec",
    "build_imprint_fingers",
    "design_fields",
    "apply_designs_mjx",
    "apply_design_c",
    "FINGER_SIDES",
]

FINGER_SIDES = ("left", "right")
APPROACH_HEIGHT_M = 0.010  # with an approach phase, the hand starts this far above its grasp height


def approach_height_m(task: TaskSpec) -> float:
    """Where the hand starts above its grasp height: APPROACH_HEIGHT_M with an approach phase
    (`sim.approach_s > 0`), else at the grasp height (the jaws start clear of the part, so the
    descent touches nothing and is not simulated)."""
    return APPROACH_HEIGHT_M if task.sim.approach_s > 0 else 0.0


# Jaw servo (each jaw): a position loop of fixed stiffness and damping, both inside the force
# clamp (a real servo's motor force is what is limited), the same for every design: the design
# sets only the clamp. Critically damped with the finger's mass (kv = 2 sqrt(kp m)); explicit in
# the Euler integrator, stable for kv dt / m < 2 (1.26 at the default 1 ms step; config.py
# allows steps up to 1.5 ms). A blocked jaw's force rises at JAW_KP x close speed (1000 N/s at
# the default 50 mm/s) to its clamp; the target may run JAW_TARGET_LEAD_M past the closed stop.
JAW_KP = JAW_SERVO_KP_N_M
JAW_KV = JAW_SERVO_KV_N_S_M
JAW_TARGET_LEAD_M = 0.05
# A rollout starts each jaw this far from the displaced part (grasp.jaw_start_m)
JAW_START_CLEARANCE_M = 0.001


def contact_solimp(sim) -> tuple[float, float, float, float, float]:
    """The contacts' solimp: impedance from 0.95 at first touch to `sim.contact_dmax` at
    `sim.contact_width_mm` penetration (MuJoCo's sigmoid, midpoint 0.5, power 2)."""
    return (0.95, sim.contact_dmax, sim.contact_width_mm * 1e-3, 0.5, 2.0)


LIFT_KP = 4000.0  # N/m
LIFT_KV = 150.0  # N s/m


@dataclasses.dataclass(frozen=True)
class Scene:
    """A compiled scene: the MjModel plus the indices the rollout and design code need."""

    model: mujoco.MjModel
    part: geometry.Part
    cut: str  # the cut family of the box fingers; "mesh" for mesh fingers
    finger_geom_ids: tuple[tuple[int, ...], tuple[int, ...]]  # (left boxes, right boxes)
    finger_body_ids: tuple[int, int]
    finger_joint_ids: tuple[int, int]
    finger_actuator_ids: tuple[int, int]
    lift_actuator_id: int
    part_body_id: int
    part_qpos_adr: int
    lift_qpos_adr: int
    part_dof_adr: int
    lift_dof_adr: int
    finger_qpos_adr: tuple[int, int]
    part_rest_z_m: float
    part_height_m: float
    part_half_length_m: float
    close_speed_m_s: float
    approach_height_m: float
    # Mesh fingers (finger_geom_ids are their mesh pieces): designs set only body/joint/actuator
    # fields, and the finger bodies stay at the blank length the meshes were made for.
    mesh_fingers: bool = False
    finger_length_m: float = 0.0

    def __hash__(self):  # scenes are cached per task; identity is enough
        return id(self)

    def __eq__(self, other):
        return self is other


def _finger_quat(side: str) -> np.ndarray:
    """Finger body orientation: finger x (base->tip) points down, finger z closes on the part."""
    q_left = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0])  # +90 deg about y
    if side == "left":
        return q_left
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.array([0.0, 0.0, 0.0, 1.0]), q_left)  # then 180 deg about z
    return out


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def _fmt_int(v) -> str:
    return " ".join(str(int(x)) for x in np.ravel(v))


MeshPieces = list[tuple[np.ndarray, np.ndarray]]  # [(vertices (V, 3) m, faces (F, 3) int)]


def _check_finger_meshes(finger_meshes) -> tuple[MeshPieces, MeshPieces]:
    if not (isinstance(finger_meshes, tuple | list) and len(finger_meshes) == 2):
        raise ValueError("finger_meshes must be a pair (left_pieces, right_pieces)")
    out = []
    for side, pieces in zip(FINGER_SIDES, finger_meshes, strict=True):
        if len(pieces) == 0:
            raise ValueError(f"finger_meshes: the {side} finger has no mesh pieces")
        checked = []
        for k, (v, f) in enumerate(pieces):
            v = np.asarray(v, np.float64)
            f = np.asarray(f, np.int64)
            if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4 or not np.all(np.isfinite(v)):
                raise ValueError(
                    f"finger_meshes: {side} piece {k} needs (V >= 4, 3) finite vertices, got "
                    f"shape {v.shape}"
                )
            if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v):
                raise ValueError(f"finger_meshes: {side} piece {k} has bad faces {f.shape}")
            checked.append((v, f))
        out.append(checked)
    return out[0], out[1]


def build_mjcf(
    task: TaskSpec,
    part: geometry.Part,
    finger_meshes: tuple[MeshPieces, MeshPieces] | None = None,
) -> str:
    """The scene's MJCF (nominal finger design from `task.finger`; boxes, or `finger_meshes`)."""
    sim = task.sim
    params = geometry.FingerParams.from_spec(task.finger)
    # One CPU program instead of ~30 eager ops, each compiled on its own on a GPU. On the host
    # also because `api.task_context` builds the scene under `jax.ensure_compile_time_eval`,
    # whose constant folding runs the trace's constant operations eagerly: on the default
    # device they were 12 more GPU compiles.
    boxes = host_jit(geometry.finger_boxes, static_argnums=1)(params, task.finger.cut)
    opening = float(params.jawdist) + float(params.stroke)
    length = float(params.length)

    assets = []
    part_geoms = []
    for i, hull in enumerate(part.hulls):
        verts = np.asarray(hull.vertices, dtype=np.float64)
        assets.append(f'<mesh name="part_hull{i}" vertex="{_fmt(verts)}"/>')
        part_geoms.append(
            f'<geom name="part_hull{i}" type="mesh" mesh="part_hull{i}" contype="0" '
            f'conaffinity="3" friction="{sim.friction_table} 0.005 0.0001" '
            f'density="{task.part.density_kg_m3}" rgba="0.7 0.7 0.75 1"/>'
        )

    def finger_body(side: str) -> str:
        sign = -1.0 if side == "left" else 1.0
        geoms = []
        if finger_meshes is not None:
            pieces = finger_meshes[FINGER_SIDES.index(side)]
            for k, (v, f) in enumerate(pieces):
                assets.append(
                    f'<mesh name="{side}_piece{k}" vertex="{_fmt(v)}" face="{_fmt_int(f)}"/>'
                )
                geoms.append(
                    f'<geom name="{side}_piece{k}" type="mesh" mesh="{side}_piece{k}" '
                    f'contype="2" conaffinity="0" priority="1" '
                    f'friction="{sim.friction_finger} 0.005 0.0001" rgba="0.3 0.5 0.8 1"/>'
                )
        for j, name in enumerate(() if finger_meshes is not None else geometry.FINGER_BOX_NAMES):
            geoms.append(
                f'<geom name="{side}_{name}" type="box" size="{_fmt(boxes.half_size[j])}" '
                f'pos="{_fmt(boxes.pos[j])}" quat="{_fmt(boxes.quat[j])}" contype="2" '
                f'conaffinity="0" priority="1" friction="{sim.friction_finger} 0.005 0.0001" '
                f'rgba="0.3 0.5 0.8 1"/>'
            )
        return f"""
      <body name="finger_{side}" pos="{sign * opening / 2:.9g} 0 {length:.9g}"
            quat="{_fmt(_finger_quat(side))}">
        <inertial pos="{length / 2:.9g} 0 -0.005" mass="{sim.finger_mass_kg}"
                  diaginertia="2e-5 2e-5 2e-5"/>
        <joint name="{side}_slide" type="slide" axis="0 0 1" limited="true"
               range="0 {float(params.stroke) / 2:.9g}"/>
        {"".join(geoms)}
      </body>"""

    rest_z = 0.0  # part meshes rest with their lowest point on z = 0
    grasp_z = sim.tip_clearance_mm * 1e-3
    fmax = max(float(params.force), 1e-6)
    gravcomp = (sim.hand_mass_kg + 2 * sim.finger_mass_kg) * 9.81
    bodies = [finger_body(side) for side in FINGER_SIDES]  # before the assets are joined
    travel = geometry.PARAM_BOUNDS["stroke"][1] / 2 + JAW_TARGET_LEAD_M

    def servo(side: str) -> str:  # ctrl: the target's speed; act: the target (m)
        return (
            f'<general name="{side}_servo" joint="{side}_slide" dyntype="integrator" '
            f'gaintype="fixed" gainprm="{JAW_KP}" biastype="affine" '
            f'biasprm="0 {-JAW_KP} {-JAW_KV}" actlimited="true" actrange="0 {travel:.9g}" '
            f'ctrllimited="false" forcelimited="true" forcerange="-{fmax:.9g} {fmax:.9g}"/>'
        )

    return f"""
<mujoco model="mjxgrip">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{sim.timestep_s}" iterations="{sim.iterations}"
          ls_iterations="{sim.ls_iterations}" cone="{sim.cone}" impratio="{sim.impratio}"
          integrator="Euler">
    <flag eulerdamp="enable"/>
  </option>
  <default>
    <geom solref="{sim.contact_timeconst_s:.9g} 1" solimp="{_fmt(contact_solimp(sim))}"
          condim="3"/>
  </default>
  <asset>
    {"".join(assets)}
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="0.5 0.5 0.01" contype="1" conaffinity="0" priority="1"
          friction="{sim.friction_table} 0.005 0.0001" rgba="0.8 0.8 0.8 1"/>
    <body name="part" pos="0 0 {rest_z:.9g}">
      <freejoint name="part_free"/>
      {"".join(part_geoms)}
    </body>
    <body name="hand" pos="0 0 {grasp_z:.9g}">
      <inertial pos="0 0 0.05" mass="{sim.hand_mass_kg}" diaginertia="1e-3 1e-3 1e-3"/>
      <joint name="lift" type="slide" axis="0 0 1" range="-0.05 0.6"/>
      {bodies[0]}
      {bodies[1]}
    </body>
  </worldbody>
  <equality>
    <joint name="jaw_sync" joint1="right_slide" joint2="left_slide" polycoef="0 1 0 0 0"
           solref="0.004 1"/>
  </equality>
  <actuator>
    <general name="lift" joint="lift" gaintype="fixed" gainprm="{LIFT_KP}" biastype="affine"
             biasprm="{gravcomp:.9g} {-LIFT_KP} {-LIFT_KV}"/>
    {servo("left")}
    {servo("right")}
  </actuator>
</mujoco>
"""


def build_scene(
    task: TaskSpec,
    part: geometry.Part | None = None,
    *,
    finger_meshes: tuple[MeshPieces, MeshPieces] | None = None,
) -> Scene:
    """Compile the scene for `task` (the part is loaded from `task.part` unless given).

    Args:
      task: the task; `task.finger` gives the nominal design (and the finger bodies' length).
      part: the part, or None to load `task.part`.
      finger_meshes: None for the parametrized box fingers, or `(left_pieces, right_pieces)`,
        each a list of convex pieces `(vertices (V, 3) metres, faces (F, 3) int)` in that
        finger's frame (x base -> tip, z the closing direction, grasping face z = 0; as
        `imprint.simulation_geoms` returns them), made for a finger of length
        `task.finger.length_mm`. Each piece becomes one mesh geom (finger collision class).

    Returns:
      The Scene; with meshes `scene.mesh_fingers` is True and `finger_geom_ids` are the pieces.

    Raises:
      ConfigError: `task.finger.kind = "imprint"` without `finger_meshes` (use
        `build_imprint_scene`), so no imprint task silently gets box fingers.
    """
    if finger_meshes is None and task.finger.kind == "imprint":
        raise ConfigError(
            "finger.kind = 'imprint' has no parametrized finger geometry: build its scene with "
            "mjxgrip.scene.build_imprint_scene(task) (mesh shapes are fixed per scene, so the "
            "design-batched evaluate_batch / optimizer take finger.kind = 'param' only)"
        )
    if part is None:
        part = geometry.load_part(task.part)
    if finger_meshes is not None:
        finger_meshes = _check_finger_meshes(finger_meshes)
    model = mujoco.MjModel.from_xml_string(build_mjcf(task, part, finger_meshes))
    name = lambda kind, n: mujoco.mj_name2id(model, kind, n)  # noqa: E731
    G, B, J, A = (
        mujoco.mjtObj.mjOBJ_GEOM,
        mujoco.mjtObj.mjOBJ_BODY,
        mujoco.mjtObj.mjOBJ_JOINT,
        mujoco.mjtObj.mjOBJ_ACTUATOR,
    )
    if finger_meshes is None:
        geom_ids = tuple(
            tuple(name(G, f"{side}_{n}") for n in geometry.FINGER_BOX_NAMES)
            for side in FINGER_SIDES
        )
    else:
        geom_ids = tuple(
            tuple(name(G, f"{side}_piece{k}") for k in range(len(pieces)))
            for side, pieces in zip(FINGER_SIDES, finger_meshes, strict=True)
        )
    joints = tuple(name(J, f"{s}_slide") for s in FINGER_SIDES)
    verts = np.concatenate([np.asarray(h.vertices) for h in part.hulls])
    return Scene(
        model=model,
        part=part,
        cut=task.finger.cut if finger_meshes is None else "mesh",
        finger_geom_ids=geom_ids,
        finger_body_ids=tuple(name(B, f"finger_{s}") for s in FINGER_SIDES),
        finger_joint_ids=joints,
        finger_actuator_ids=tuple(name(A, f"{s}_servo") for s in FINGER_SIDES),
        lift_actuator_id=name(A, "lift"),
        part_body_id=name(B, "part"),
        part_qpos_adr=int(model.jnt_qposadr[name(J, "part_free")]),
        lift_qpos_adr=int(model.jnt_qposadr[name(J, "lift")]),
        part_dof_adr=int(model.jnt_dofadr[name(J, "part_free")]),
        lift_dof_adr=int(model.jnt_dofadr[name(J, "lift")]),
        finger_qpos_adr=tuple(int(model.jnt_qposadr[j]) for j in joints),
        part_rest_z_m=0.0,
        part_height_m=float(verts[:, 2].max() - verts[:, 2].min()),
        part_half_length_m=float(np.abs(verts[:, 0]).max()),
        close_speed_m_s=task.sim.close_speed_mm_s * 1e-3,
        approach_height_m=approach_height_m(task),
        mesh_fingers=finger_meshes is not None,
        finger_length_m=task.finger.length_mm * 1e-3 if finger_meshes is not None else 0.0,
    )


# ---------------------------------------------------------------------------------------------
# Designs -> model fields


def design_fields(scene: Scene, params: geometry.FingerParams) -> dict[str, jax.Array]:
    """Model fields that a finger design sets, as pure jnp (any batch shape `...`).

    Returns a dict of field name -> (values, index) pairs' values with leading batch shape, for
    the geoms / bodies / joints / actuators listed in `scene`. Both fingers are the same design;
    the right finger's body is the left one rotated 180 degrees about the hand axis.

    A scene with mesh fingers takes no geom fields (its shapes are fixed): only jawdist, stroke
    and force act, and the finger bodies stay at `scene.finger_length_m` (the mesh's length).
    """
    opening = params.jawdist + params.stroke
    zero = jnp.zeros_like(params.length)
    length = params.length if not scene.mesh_fingers else zero + scene.finger_length_m
    body_pos = jnp.stack(
        [
            jnp.stack([-opening / 2, zero, length], -1),
            jnp.stack([opening / 2, zero, length], -1),
        ],
        -2,
    )
    jnt_range = jnp.stack([zero, params.stroke / 2], -1)
    jnt_range = jnp.stack([jnt_range, jnt_range], -2)
    force = jnp.stack([-params.force, params.force], -1)
    fields = {
        "body_pos": body_pos,
        "jnt_range": jnt_range,
        "actuator_forcerange": jnp.stack([force, force], -2),
    }
    if scene.mesh_fingers:
        return fields
    boxes = geometry.finger_boxes(params, scene.cut)
    batch = jnp.shape(params.length)
    both = lambda x: jnp.concatenate([x, x], axis=-2 if x.ndim > len(batch) + 1 else -1)  # noqa: E731
    half = boxes.half_size
    aabb = jnp.concatenate([jnp.zeros_like(half), half], axis=-1)
    return {
        "geom_size": both(half),
        "geom_pos": both(boxes.pos),
        "geom_quat": both(boxes.quat),
        "geom_rbound": both(boxes.rbound),
        "geom_aabb": both(aabb),
        **fields,
    }


def _field_index(scene: Scene, field: str) -> np.ndarray:
    geom_fields = {}
    if not scene.mesh_fingers:  # mesh pieces keep the sizes and poses they were compiled with
        geoms = np.array(scene.finger_geom_ids[0] + scene.finger_geom_ids[1])
        geom_fields = {
            f: geoms for f in ("geom_size", "geom_pos", "geom_quat", "geom_rbound", "geom_aabb")
        }
    if field not in geom_fields and field.startswith("geom_"):
        raise ValueError(f"{field} is not a design field of a scene with mesh fingers")
    return {
        **geom_fields,
        "body_pos": np.array(scene.finger_body_ids),
        "jnt_range": np.array(scene.finger_joint_ids),
        "actuator_forcerange": np.array(scene.finger_actuator_ids),
    }[field]


def apply_designs_mjx(mx: Any, scene: Scene, params: geometry.FingerParams) -> tuple[Any, Any]:
    """A batched mjx.Model for a batch of designs, and its `in_axes` pytree for `jax.vmap`.

    Args:
      mx: the scene's mjx.Model (`mjx.put_model(scene.model)`).
      scene: the Scene.
      params: FingerParams with leading batch axis (num_designs,).

    Returns:
      (model, in_axes): fields set by the design carry the batch axis 0, all others None.
    """
    fields = design_fields(scene, params)
    updates = {}
    for name, value in fields.items():
        base = getattr(mx, name)
        idx = _field_index(scene, name)
        num = value.shape[0]
        tiled = jnp.broadcast_to(base, (num,) + base.shape)
        # Implementations lay some fields out differently (MJX-Warp keeps geom_aabb as
        # (ngeom, 2, 3), the JAX one as (ngeom, 6)): reshape to the model's own layout.
        value = value.reshape((num, len(idx)) + base.shape[1:])
        updates[name] = tiled.at[:, idx].set(value.astype(base.dtype))
    batched = mx.tree_replace(updates)
    in_axes = jax.tree_util.tree_map(lambda _: None, mx).tree_replace({k: 0 for k in updates})
    return batched, in_axes


_design_fields_host = host_jit(design_fields, static_argnums=0)  # the C engine's path


def apply_design_c(scene: Scene, params: geometry.FingerParams) -> mujoco.MjModel:
    """A copy of the scene's MjModel with one (unbatched) finger design applied.

    The compiler derived two things from the nominal finger that C MuJoCo (not MJX) uses: each
    body's bounding-volume hierarchy (`bvh_aabb`), which culls collisions, and `geom_sameframe`,
    which skips the pose of a geom that shares its body's frame. Both are redone for the design's
    boxes; stale, a box that moved out of its nominal bounds would miss its contacts."""
    m = copy.copy(scene.model)
    fields = _design_fields_host(scene, params)
    for name, value in fields.items():
        target = getattr(m, name)
        idx = _field_index(scene, name)
        target[idx] = np.asarray(value, dtype=target.dtype).reshape(target[idx].shape)
    if not scene.mesh_fingers:
        geoms = np.array(scene.finger_geom_ids[0] + scene.finger_geom_ids[1])
        # the compiler marked geoms sharing their body's frame (skipped in the kinematics); a
        # design moves and turns them, so their poses must be computed
        m.geom_sameframe[geoms] = mujoco.mjtSameFrame.mjSAMEFRAME_NONE
        for body in scene.finger_body_ids:
            _refit_bvh(m, body)
    return m


def _refit_bvh(m: mujoco.MjModel, body: int) -> None:
    """Recompute the AABBs of a body's BVH in place from its geoms' current pos/quat/aabb:
    leaves bound their geom, inner nodes their children. As the compiler does, the boxes are
    (centre, half-size) in the body's inertial frame (`body_ipos`, `body_iquat`)."""

    def mat(q):
        r = np.empty(9)
        mujoco.mju_quat2Mat(r, q)
        return r.reshape(3, 3)

    adr, num = int(m.body_bvhadr[body]), int(m.body_bvhnum[body])
    aabb = m.bvh_aabb.reshape(-1, 6)
    child = m.bvh_child.reshape(-1, 2)
    inertial = mat(m.body_iquat[body]).T  # body frame -> inertial frame
    lo = np.empty((num, 3))
    hi = np.empty((num, 3))
    for k in reversed(range(num)):  # children come after their parent
        g = int(m.bvh_nodeid[adr + k])
        if g >= 0:
            rot = inertial @ mat(m.geom_quat[g])
            centre = inertial @ (m.geom_pos[g] - m.body_ipos[body]) + rot @ m.geom_aabb[g, :3]
            half = np.abs(rot) @ m.geom_aabb[g, 3:]
            lo[k], hi[k] = centre - half, centre + half
        else:
            a, b = child[adr + k]
            lo[k], hi[k] = np.minimum(lo[a], lo[b]), np.maximum(hi[a], hi[b])
    aabb[adr : adr + num] = np.concatenate([(lo + hi) / 2, (hi - lo) / 2], axis=-1)


# ---------------------------------------------------------------------------------------------
# Imprint fingers (finger.kind = "imprint")

# imprint-module names in its error messages -> the config keys (and units) they come from
_IMPRINT_KEYS = (
    ("imprint.press_depth_m", "finger.press_depth_mm"),
    ("imprint.clearance_m", "finger.clearance_mm"),
    ("imprint.sweep_theta_rad", "finger.sweep_theta_deg"),
    ("imprint.sweep_z_m", "finger.sweep_z_mm"),
    ("imprint.num_sweep_theta", "finger.num_sweep_theta"),
    ("imprint.num_sweep_z", "finger.num_sweep_z"),
    ("imprint.max_pieces", "finger.max_pieces"),
    ("imprint.max_piece_vertices", "finger.max_piece_vertices"),
    ("depth = ", "finger.depth_mm"),
    ("needs depth", "finger.depth_mm"),
    ("length = ", "finger.length_mm"),
    ("width", "finger.width_mm"),
    ("tip_clearance", "sim.tip_clearance_mm"),
)


def imprint_spec(finger: FingerSpec):
    """The `imprint.ImprintSpec` of a FingerSpec's imprint settings (mm, deg -> m, rad).

    The CoACD threshold, fill and surface-deviation bounds and the wall thickness stay at the
    ImprintSpec defaults (validated there; see mjxgrip/imprint.py).
    """
    from mjxgrip import imprint

    try:
        return imprint.ImprintSpec(
            press_depth_m=finger.press_depth_mm * 1e-3,
            clearance_m=finger.clearance_mm * 1e-3,
            sweep_theta_rad=math.radians(finger.sweep_theta_deg),
            num_sweep_theta=finger.num_sweep_theta,
            sweep_z_m=finger.sweep_z_mm * 1e-3,
            num_sweep_z=finger.num_sweep_z,
            max_pieces=finger.max_pieces,
            max_piece_vertices=finger.max_piece_vertices,
        )
    except ValueError as e:
        raise _imprint_config_error(finger, None, e) from e


def _imprint_config_error(finger: FingerSpec, task: TaskSpec | None, err: Exception) -> ConfigError:
    """Re-raise an imprint-module error naming the config keys it is about (with their values)."""
    msg = str(err)
    keys = []
    for token, key in _IMPRINT_KEYS:
        if token in msg and key not in keys:
            keys.append(key)
    if not keys:
        keys = ["finger.press_depth_mm", "finger.length_mm", "finger.width_mm", "finger.depth_mm"]
    values = []
    for key in keys:
        section, name = key.split(".")
        source = finger if section == "finger" else (task.sim if task is not None else None)
        if source is not None:
            values.append(f"{key} = {getattr(source, name)!r}")
    return ConfigError(f"finger.kind = 'imprint': {', '.join(values)}: {msg}")


def build_imprint_fingers(task: TaskSpec, part: geometry.Part | None = None):
    """The task's left and right imprint fingers (`imprint.imprint_fingers` on the part's mesh).

    The blank is `task.finger` length x width x depth, the tip `task.sim.tip_clearance_mm` above
    the table (the grasp height of the scene), the imprint settings `imprint_spec(task.finger)`.

    Returns:
      (left, right) `imprint.ImprintFinger`, each in its finger frame (= that finger body's frame).

    Raises:
      ConfigError: a part that does not fit the blank, a clearance or sweep that cuts it through,
        or a decomposition over the piece/vertex bounds; the message names the config keys.
    """
    from mjxgrip import imprint

    if part is None:
        part = geometry.load_part(task.part)
    spec = imprint_spec(task.finger)
    f = task.finger
    try:
        return imprint.imprint_fingers(
            part.mesh,
            length=f.length_mm * 1e-3,
            width=f.width_mm * 1e-3,
            depth=f.depth_mm * 1e-3,
            tip_clearance=task.sim.tip_clearance_mm * 1e-3,
            spec=spec,
        )
    except ValueError as e:
        raise _imprint_config_error(f, task, e) from e


def build_imprint_scene(task: TaskSpec, part: geometry.Part | None = None):
    """The scene with the task's imprint fingers, and the fingers.

    The jaw closes on the part: a seated part holds the faces `report["jaw_distance_m"]` apart
    (the part's length less twice the press depth), so the jaws must be able to close that far
    (`finger.jawdist_mm` at most that distance; the default 0 also lets an empty grasp close
    fully, which classifies it as missed) and open wider than the part (`jawdist + stroke` more
    than its length along the closing axis).

    Returns:
      (scene, (left, right)): a Scene with mesh fingers and the two `imprint.ImprintFinger`.

    Raises:
      ConfigError: see `build_imprint_fingers`, and jaw settings that cannot reach the seat.
    """
    if part is None:
        part = geometry.load_part(task.part)
    f = task.finger
    # checked before the (seconds-long) construction; equals report["jaw_distance_m"]
    extent_mm = float(part.mesh.extents[0]) * 1e3
    seat_mm = extent_mm - 2.0 * f.press_depth_mm
    if seat_mm > 0.0 and f.jawdist_mm > seat_mm:
        raise ConfigError(
            f"finger.jawdist_mm = {f.jawdist_mm!r} is out of range for an imprint finger: the "
            f"seated faces are {seat_mm:.3f} mm apart; allowed [0, {seat_mm:.3f}]"
        )
    if f.jawdist_mm + f.stroke_mm <= extent_mm:
        raise ConfigError(
            f"finger.stroke_mm = {f.stroke_mm!r} is too small for an imprint finger: the open jaws "
            f"(jawdist_mm + stroke_mm = {f.jawdist_mm + f.stroke_mm:.3f} mm) must clear the part "
            f"({extent_mm:.3f} mm long); allowed > {extent_mm - f.jawdist_mm:.3f}"
        )
    from mjxgrip import imprint

    left, right = build_imprint_fingers(task, part)
    meshes = (imprint.simulation_geoms(left), imprint.simulation_geoms(right))
    return build_scene(task, part, finger_meshes=meshes), (left, right)


def _mm_units(value: Any, key: str = "") -> Any:
    """Plain-data report in mm: keys ending in _m3 / _m become _mm3 / _mm (values scaled)."""
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if k.endswith("_m3"):
                out[k[:-3] + "_mm3"] = _mm_units(v, "m3")
            elif k.endswith("_m"):
                out[k[:-2] + "_mm"] = _mm_units(v, "m")
            else:
                out[k] = _mm_units(v, key)
        return out
    if isinstance(value, list):
        return [_mm_units(v, key) for v in value]
    if isinstance(value, float) and key in ("m", "m3"):
        return value * (1e3 if key == "m" else 1e9)
    return value


_REPORT_KEYS = (
    "jaw_distance_m",
    "num_poses",
    "volume_m3",
    "removed_volume_m3",
    "nominal_removed_volume_m3",
    "walls_m",
    "num_pieces",
    "piece_vertex_counts",
    "num_dropped_pieces",
    "dropped_volume_m3",
    "pieces_volume_m3",
    "volume_deviation",
    "excess_volume_m3",
    "missing_volume_m3",
    "pocket_fill_fraction",
    "surface_deviation_m",
    "decomposition_s",
)


def imprint_metrics(task: TaskSpec, fingers) -> tuple[dict[str, float], dict[str, Any]]:
    """Manufacturing metrics and the imprint report of an imprint finger pair (for reports).

    Returns:
      (finger, imprint): `finger` has the keys of a parametrized finger's block in `mjxgrip
      align`'s metrics: volume_mm3 (mean of the two fingers, which differ), volume_index
      (1 - V / (2 x blank), as for a parametrized finger) and stress_index (the cantilever model of
      `geometry.stress_index` with the section under the imprint's deepest point, no chamfer:
      conservative like the parametrized one). `imprint` holds per side ("left", "right") the
      construction and decomposition report in mm: pieces, vertex counts, volumes, volume
      deviation, pocket fill and surface deviation.
    """
    f = task.finger
    blank = f.length_mm * f.width_mm * f.depth_mm  # mm^3
    volumes = [fg.report["volume_m3"] * 1e9 for fg in fingers]
    volume = float(np.mean(volumes))
    back = min(fg.report["walls_m"]["back"] for fg in fingers)
    params = geometry.FingerParams.from_spec(f)
    params = params._replace(
        chfdepth=jnp.float32(0.0), cutdepth=jnp.float32(f.width_mm * 1e-3 - back)
    )
    stress = geometry.stress_index(params, "v", task.align.stress_limit_mpa * 1e6)
    finger = {
        "volume_mm3": volume,
        "volume_index": 1.0 - volume / (2.0 * blank),
        "stress_index": float(stress),
    }
    report = {
        side: _mm_units({k: fg.report[k] for k in _REPORT_KEYS if k in fg.report})
        for side, fg in zip(FINGER_SIDES, fingers, strict=True)
    }
    return finger, report


def export_imprint_stls(fingers, out_dir, *, units: str = "mm") -> list:
    """Write `finger_left.stl` and `finger_right.stl` (each in its finger frame) into `out_dir`.

    Args:
      fingers: (left, right) `imprint.ImprintFinger`.
      out_dir: folder.
      units: "mm" (scaled by 1000, as `geometry.export_finger_stl`) or "m".

    Returns:
      The two paths.
    """
    scales = {"m": 1.0, "mm": 1e3}
    if units not in scales:
        raise ValueError(f"export_imprint_stls: units = {units!r} is not allowed: 'm' or 'mm'")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for side, fg in zip(FINGER_SIDES, fingers, strict=True):
        mesh = fg.mesh.copy()
        mesh.apply_scale(scales[units])
        path = out / f"finger_{side}.stl"
        mesh.export(path, file_type="stl")
        paths.append(path)
    return paths
