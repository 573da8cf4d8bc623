"""Scene: MJCF for table, part and parallel gripper; a batch of finger designs applied to a model.

World frame: the table top is the plane z = 0; the gripper closes along world x; the nominal part
pose puts the part frame at the origin with its long axis along x.

The gripper: a `hand` body on a vertical slide joint (`lift`, position servo with gravity
compensation) carries two finger bodies on slide joints along their closing axes. Each finger is
driven by a force motor (`force` newtons) against joint damping, so it closes at a bounded speed
(`SimSpec.close_speed_mm_s`) and squeezes with exactly `force` once blocked, like an electric
parallel gripper; a joint equality couples the two jaws (rack and pinion), so the jaws stay
symmetric about the hand axis and a grasped part is centred between them.

Finger geometry is the fixed set of `geometry.NUM_FINGER_BOXES` boxes per finger (see
`mjxgrip.geometry.finger_boxes`). Everything that depends on the finger design lives in traced
`mjx.Model` fields (geom size/pos/quat/rbound/aabb, finger body positions, joint ranges and damping,
actuator gains and force ranges), so one compiled rollout serves a whole batch of designs.

Collision filtering (contype/conaffinity): table (1, 0), finger boxes (2, 0), part (0, 3): only
finger<->part and part<->table collide; finger<->table and finger<->finger never do.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjxgrip import geometry
from mjxgrip.config import TaskSpec

__all__ = [
    "Scene",
    "build_scene",
    "design_fields",
    "apply_designs_mjx",
    "apply_design_c",
    "FINGER_SIDES",
]

FINGER_SIDES = ("left", "right")
HAND_MASS_KG = 0.3
FINGER_MASS_KG = 0.05
APPROACH_HEIGHT_M = 0.010  # the hand starts this far above its grasp height
# Motor command while closing: far above any force limit, so each motor saturates at exactly its
# per-design `actuator_forcerange` (= the finger's `force`), also when that is 0.
MOTOR_SATURATE = 1e4
# Contact softness: a time constant of 2 time steps (the stiffest MuJoCo integrates stably) keeps
# finger<->part penetration near 0.2 mm at 20 N on the ~20 g default part (checked in tests).
# A higher impedance (dmax 0.99+) or impratio > 2 made the Newton solver diverge on this light
# part (measured: 5 of 36 perturbed grasps blew up), so both stay moderate; see SimSpec.
SOLREF = (0.004, 1.0)
SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)
LIFT_KP = 4000.0  # N/m
LIFT_KV = 150.0  # N s/m


@dataclasses.dataclass(frozen=True)
class Scene:
    """A compiled scene: the MjModel plus the indices the rollout and design code need."""

    model: mujoco.MjModel
    part: geometry.Part
    cut: str
    finger_geom_ids: tuple[tuple[int, ...], tuple[int, ...]]  # (left boxes, right boxes)
    finger_body_ids: tuple[int, int]
    finger_joint_ids: tuple[int, int]
    finger_actuator_ids: tuple[int, int]
    lift_actuator_id: int
    part_body_id: int
    part_qpos_adr: int
    lift_qpos_adr: int
    finger_qpos_adr: tuple[int, int]
    part_rest_z_m: float
    part_height_m: float
    part_half_length_m: float
    close_speed_m_s: float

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


def build_mjcf(task: TaskSpec, part: geometry.Part) -> str:
    """The scene's MJCF (nominal finger design from `task.finger`)."""
    sim = task.sim
    params = geometry.FingerParams.from_spec(task.finger)
    boxes = jax.tree_util.tree_map(np.asarray, geometry.finger_boxes(params, task.finger.cut))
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
        for j, name in enumerate(geometry.FINGER_BOX_NAMES):
            geoms.append(
                f'<geom name="{side}_{name}" type="box" size="{_fmt(boxes.half_size[j])}" '
                f'pos="{_fmt(boxes.pos[j])}" quat="{_fmt(boxes.quat[j])}" contype="2" '
                f'conaffinity="0" friction="{sim.friction_finger} 0.005 0.0001" '
                f'rgba="0.3 0.5 0.8 1"/>'
            )
        return f"""
      <body name="finger_{side}" pos="{sign * opening / 2:.9g} 0 {length:.9g}"
            quat="{_fmt(_finger_quat(side))}">
        <inertial pos="{length / 2:.9g} 0 -0.005" mass="{FINGER_MASS_KG}"
                  diaginertia="2e-5 2e-5 2e-5"/>
        <joint name="{side}_slide" type="slide" axis="0 0 1" limited="true"
               range="0 {float(params.stroke) / 2:.9g}" damping="{damping:.9g}"/>
        {"".join(geoms)}
      </body>"""

    rest_z = 0.0  # part meshes rest with their lowest point on z = 0
    grasp_z = sim.tip_clearance_mm * 1e-3
    fmax = max(float(params.force), 1e-6)
    damping = float(params.force) / (sim.close_speed_mm_s * 1e-3)
    gravcomp = (HAND_MASS_KG + 2 * FINGER_MASS_KG) * 9.81
    return f"""
<mujoco model="mjxgrip">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{sim.timestep_s}" iterations="{sim.iterations}"
          ls_iterations="{sim.ls_iterations}" cone="{sim.cone}" impratio="{sim.impratio}"
          integrator="Euler">
    <flag eulerdamp="enable"/>
  </option>
  <default>
    <geom solref="{_fmt(SOLREF)}" solimp="{_fmt(SOLIMP)}" condim="3"/>
  </default>
  <asset>
    {"".join(assets)}
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="0.5 0.5 0.01" contype="1" conaffinity="0"
          friction="{sim.friction_table} 0.005 0.0001" rgba="0.8 0.8 0.8 1"/>
    <body name="part" pos="0 0 {rest_z:.9g}">
      <freejoint name="part_free"/>
      {"".join(part_geoms)}
    </body>
    <body name="hand" pos="0 0 {grasp_z:.9g}">
      <inertial pos="0 0 0.05" mass="{HAND_MASS_KG}" diaginertia="1e-3 1e-3 1e-3"/>
      <joint name="lift" type="slide" axis="0 0 1" range="-0.05 0.6"/>
      {finger_body("left")}
      {finger_body("right")}
    </body>
  </worldbody>
  <equality>
    <joint name="jaw_sync" joint1="right_slide" joint2="left_slide" polycoef="0 1 0 0 0"
           solref="0.004 1"/>
  </equality>
  <actuator>
    <general name="lift" joint="lift" gaintype="fixed" gainprm="{LIFT_KP}" biastype="affine"
             biasprm="{gravcomp:.9g} {-LIFT_KP} {-LIFT_KV}"/>
    <motor name="left_motor" joint="left_slide" gear="1" ctrllimited="false"
           forcelimited="true" forcerange="-{fmax:.9g} {fmax:.9g}"/>
    <motor name="right_motor" joint="right_slide" gear="1" ctrllimited="false"
           forcelimited="true" forcerange="-{fmax:.9g} {fmax:.9g}"/>
  </actuator>
</mujoco>
"""


def build_scene(task: TaskSpec, part: geometry.Part | None = None) -> Scene:
    """Compile the scene for `task` (the part is loaded from `task.part` unless given)."""
    if part is None:
        part = geometry.load_part(task.part)
    model = mujoco.MjModel.from_xml_string(build_mjcf(task, part))
    name = lambda kind, n: mujoco.mj_name2id(model, kind, n)  # noqa: E731
    G, B, J, A = (
        mujoco.mjtObj.mjOBJ_GEOM,
        mujoco.mjtObj.mjOBJ_BODY,
        mujoco.mjtObj.mjOBJ_JOINT,
        mujoco.mjtObj.mjOBJ_ACTUATOR,
    )
    geom_ids = tuple(
        tuple(name(G, f"{side}_{n}") for n in geometry.FINGER_BOX_NAMES) for side in FINGER_SIDES
    )
    joints = tuple(name(J, f"{s}_slide") for s in FINGER_SIDES)
    verts = np.concatenate([np.asarray(h.vertices) for h in part.hulls])
    return Scene(
        model=model,
        part=part,
        cut=task.finger.cut,
        finger_geom_ids=geom_ids,
        finger_body_ids=tuple(name(B, f"finger_{s}") for s in FINGER_SIDES),
        finger_joint_ids=joints,
        finger_actuator_ids=tuple(name(A, f"{s}_motor") for s in FINGER_SIDES),
        lift_actuator_id=name(A, "lift"),
        part_body_id=name(B, "part"),
        part_qpos_adr=int(model.jnt_qposadr[name(J, "part_free")]),
        lift_qpos_adr=int(model.jnt_qposadr[name(J, "lift")]),
        finger_qpos_adr=tuple(int(model.jnt_qposadr[j]) for j in joints),
        part_rest_z_m=0.0,
        part_height_m=float(verts[:, 2].max() - verts[:, 2].min()),
        part_half_length_m=float(np.abs(verts[:, 0]).max()),
        close_speed_m_s=task.sim.close_speed_mm_s * 1e-3,
    )


# ---------------------------------------------------------------------------------------------
# Designs -> model fields


def design_fields(scene: Scene, params: geometry.FingerParams) -> dict[str, jax.Array]:
    """Model fields that a finger design sets, as pure jnp (any batch shape `...`).

    Returns a dict of field name -> (values, index) pairs' values with leading batch shape, for
    the geoms / bodies / joints / actuators listed in `scene`. Both fingers are the same design;
    the right finger's body is the left one rotated 180 degrees about the hand axis.
    """
    boxes = geometry.finger_boxes(params, scene.cut)
    batch = jnp.shape(params.length)
    both = lambda x: jnp.concatenate([x, x], axis=-2 if x.ndim > len(batch) + 1 else -1)  # noqa: E731
    half = boxes.half_size
    aabb = jnp.concatenate([jnp.zeros_like(half), half], axis=-1)
    opening = params.jawdist + params.stroke
    zero = jnp.zeros_like(params.length)
    body_pos = jnp.stack(
        [
            jnp.stack([-opening / 2, zero, params.length], -1),
            jnp.stack([opening / 2, zero, params.length], -1),
        ],
        -2,
    )
    jnt_range = jnp.stack([zero, params.stroke / 2], -1)
    jnt_range = jnp.stack([jnt_range, jnt_range], -2)
    damping = params.force / scene.close_speed_m_s
    force = jnp.stack([-params.force, params.force], -1)
    return {
        "geom_size": both(half),
        "geom_pos": both(boxes.pos),
        "geom_quat": both(boxes.quat),
        "geom_rbound": both(boxes.rbound),
        "geom_aabb": both(aabb),
        "body_pos": body_pos,
        "jnt_range": jnt_range,
        "dof_damping": jnp.stack([damping, damping], -1),
        "actuator_forcerange": jnp.stack([force, force], -2),
    }


def _field_index(scene: Scene, field: str) -> np.ndarray:
    geoms = np.array(scene.finger_geom_ids[0] + scene.finger_geom_ids[1])
    m = scene.model
    return {
        "geom_size": geoms,
        "geom_pos": geoms,
        "geom_quat": geoms,
        "geom_rbound": geoms,
        "geom_aabb": geoms,
        "body_pos": np.array(scene.finger_body_ids),
        "jnt_range": np.array(scene.finger_joint_ids),
        "dof_damping": np.array([m.jnt_dofadr[j] for j in scene.finger_joint_ids]),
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
        updates[name] = tiled.at[:, idx].set(value.astype(base.dtype))
    batched = mx.tree_replace(updates)
    in_axes = jax.tree_util.tree_map(lambda _: None, mx).tree_replace({k: 0 for k in updates})
    return batched, in_axes


def apply_design_c(scene: Scene, params: geometry.FingerParams) -> mujoco.MjModel:
    """A copy of the scene's MjModel with one (unbatched) finger design applied."""
    m = copy.copy(scene.model)
    fields = jax.tree_util.tree_map(np.asarray, design_fields(scene, params))
    for name, value in fields.items():
        target = getattr(m, name)
        idx = _field_index(scene, name)
        target[idx] = np.asarray(value, dtype=target.dtype).reshape(target[idx].shape)
    return m
