"""Imprint fingers: the cut-out is the imprint the part leaves in a finger blank.

Imprint fingers
===============

An *imprint finger* is a finger blank (a box: length x width x depth) from which the part, placed at
its nominal in-hand pose, is subtracted, optionally swept over a set of poses so the imprint gets a
lead-in, and optionally grown by a clearance. The result is a watertight mesh (exported as STL) and,
for simulation, a bounded set of small convex pieces that MuJoCo/MJX can collide.

Frames and conventions (metres, radians)
----------------------------------------
* Part mesh: trimesh, z up, resting on the table with its bottom at z = 0, long axis along x. The
  *grasp point* g is the centre of the part's bounding box in x and y; the gripper is centred over
  it and closes along x.
* Left finger (at -x, closing +x). Finger frame: origin at the finger base on the grasping face,
  laterally centred; x_f runs base -> tip (tip at x_f = length, pointing down), z_f is the closing
  direction (grasping face z_f = 0, finger material at z_f in [-width, 0], part at z_f > 0), y_f is
  lateral (|y_f| <= depth / 2). With the tip `tip_clearance` above the table a part-frame point
  (x, y, z) maps to x_f = length + tip_clearance - z, y_f = y - g_y, z_f = x - x_contact, a proper
  rotation. `x_contact = g_x - (extent_x / 2 - press_depth_m)` is the x of the grasping face: the
  part's -x end sits `press_depth_m` deep in the blank at the nominal pose.
* Right finger: the same construction applied to the part rotated 180 deg about the vertical axis
  through g. On the default lever the left imprint holds the big boss (R = 5 mm) and the right one
  the small boss (R = 4 mm): two different fingers. Its frame is the left one rotated 180 deg about
  that axis; `report["finger_to_part"]` holds each finger frame's 4x4 pose in the part frame.
* Jaw distance at the nominal pose (faces apart with the part seated): extent_x - 2 press_depth_m.

Construction
------------
1. Clearance: the part is dilated by the Minkowski sum with a polyhedral sphere of radius
   `clearance_m` (manifold3d's `minkowski_sum`; an icosphere with its vertices on the sphere, so the
   offset is exact at the vertices and at least 0.98 clearance_m between them). Exact for any part,
   fastest for convex ones.
2. Sweep (lead-in): the tool is the union of the dilated part over a set of poses (theta about the
   vertical through g, w = withdrawal along the closing axis, away from this finger):
   (0, 0) and (s_j theta_max u_i, s_j w_max) for s_j = j / num_sweep_z (j = 1..num_sweep_z),
   u_i = linspace(-1, 1, num_sweep_theta). The copies turned further also sit further out, which is
   the path of a part that the closing jaws turn back into the seat: with sweep_z_m > 0 the imprint
   is a funnel that admits +-theta_max at its mouth and holds theta = 0 at the seat; with
   sweep_z_m = 0 it is a plain rotation sweep (a pocket loose in theta by +-theta_max).
3. Boolean: blank minus the tool (trimesh.boolean, engine="manifold"), then sliver edges below
   0.1 um collapsed (manifold3d `simplify`; surfaces move < 0.1 um) so the mesh stays watertight
   through trimesh's vertex merging and an STL round trip; checked watertight and a single body.
   The tool must leave walls of at least `min_wall_m` to the back face, the side faces and the
   base; the imprint opens through the grasping face and may open through the tip.
4. Convex decomposition: CoACD (`threshold`, no preprocessing since the input is manifold); each
   hull with more than `max_piece_vertices` vertices is replaced by the hull of a farthest-point
   subset of its vertices (a subset of a hull lies inside it, so simplification never adds
   material); slivers below 0.001 mm^3 are dropped (counted in the report). More than
   `max_pieces` pieces is an error (raise `threshold` or `max_pieces`).
5. Report: volumes, the union of the pieces against the mesh (relative volume deviation, excess =
   pieces outside the mesh, i.e. material that fills the imprint, as a fraction of the removed
   volume, and missing volume), and the surface deviation: exact point-to-triangle distances of
   samples on each surface to the other (max and mean, metres; samples on cut faces shared by two
   pieces are left out). A decomposition that fills more than `max_pocket_fill` of the imprint, or
   whose surface misses the mesh surface by more than `max_surface_deviation_m` (coverage, rechecked
   after simplification), is an error.

Use
---
    left, right = imprint_fingers(default_part_mesh(), length=0.04, width=0.012, depth=0.02,
                                  tip_clearance=0.001, spec=ImprintSpec(press_depth_m=0.003))
    export_stl(left, "left.stl")
    for vertices, faces in simulation_geoms(left):   # finger frame, metres, float32 / int32
        ...  # one <mesh> asset + one geom on the left finger body each
    left.report["finger_to_part"]   # 4x4 pose of the finger frame in the part frame (nominal)
    left.report["jaw_distance_m"]   # faces apart with the part seated

MJX note: mesh shapes cannot be batched across designs in MJX (geom types and meshes are static), so
an imprint finger is evaluated by batching over perturbations, one design per compile.

Measured (default lever, blank 40 x 12 x 20 mm, tip 1 mm above the table, press 3 mm, default
decomposition, 2-core CPU):
* no sweep: 135 / 118 mm^3 removed (left / right), 9 / 11 pieces of <= 10 vertices, volume
  deviation 1e-4, pieces fill 1.2 % / 0.9 % of the imprint, surface deviation max 0.15 / 0.06 mm,
  mean < 1 um; about 4 s for both fingers (CoACD 1.6 + 2.2 s);
* clearance 0.2 mm + sweep +-10 deg with a 2 mm lead-in (16 poses): 163 / 150 mm^3, 15 / 10
  pieces of <= 14 vertices, fill 2-3.5 %, surface deviation max 0.13 mm; about 11 s for both;
* coarser CoACD (threshold 0.05) fills 30 % of the imprint and is rejected by `max_pocket_fill`.

Bad input raises ValueError naming the parameter and the allowed range: spec fields out of range,
a part that does not fit the blank (`depth`, `press_depth_m`, `length`, `tip_clearance`, `width`),
a clearance or sweep that cuts the blank through (`clearance_m`, `sweep_theta_rad` / `sweep_z_m`),
and a decomposition over the bounds (`max_pieces`, `threshold`, `max_piece_vertices`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import trimesh

__all__ = [
    "ImprintSpec",
    "ImprintFinger",
    "sweep_poses",
    "imprint_mesh",
    "decompose_imprint",
    "imprint_fingers",
    "simulation_geoms",
    "export_stl",
    "surface_distances",
]

_ENGINE = "manifold"
_SPHERE_SUBDIVISIONS = 2  # 162-vertex icosphere for the clearance offset
_EPS_M = 1e-7  # geometric tolerance for fit checks (float32 booleans)
_CLEAN_TOL_M = 1e-7  # sliver edges shorter than this are collapsed after the boolean
_MIN_PIECE_VOLUME_M3 = 1e-12  # 0.001 mm^3: smaller hulls are dropped (slivers)
_SHARED_FACE_TOL_M = 2e-5  # faces of two pieces closer than this are a shared cut face


def _check(name: str, value: Any, lo: float, hi: float, *, integer: bool = False, lo_open=False):
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if ok and integer:
        ok = int(value) == value
    if ok:
        ok = (lo < value if lo_open else lo <= value) and value <= hi
    if not ok:
        kind = "an integer" if integer else "a number"
        bracket = "(" if lo_open else "["
        raise ValueError(
            f"imprint.{name} = {value!r} is out of range: allowed {kind} in {bracket}{lo}, {hi}]"
        )


@dataclasses.dataclass(frozen=True)
class ImprintSpec:
    """Static settings of the imprint construction and its convex decomposition (SI units).

    Attributes:
      press_depth_m: how deep the part's end sits in the blank at the nominal pose, (0, 0.05].
      clearance_m: outward offset of the part before subtracting, [0, 0.005].
      sweep_theta_rad: largest rotation of the swept copies about the vertical, [0, pi/2].
      num_sweep_theta: rotation samples per sweep level, [1, 65].
      sweep_z_m: withdrawal along the closing axis of the copies at the largest rotation (lead-in
        length), [0, 0.05].
      num_sweep_z: sweep levels between the seat and the mouth, [1, 32].
      max_pieces: bound on the convex pieces, [1, 64].
      max_piece_vertices: bound on the vertices of one piece, [8, 256].
      threshold: CoACD concavity threshold (smaller = finer, more pieces), [0.01, 1].
      max_pocket_fill: largest fraction of the removed volume the pieces may fill, [0, 1].
      max_surface_deviation_m: largest distance of the imprint mesh surface from the pieces'
        surface (coverage after simplification), [1e-6, 0.01].
      min_wall_m: thinnest wall the imprint may leave to the back, side and base faces, [0, 0.01].
      num_surface_samples: samples per surface for the surface deviation, [100, 100000].
      seed: seed of CoACD and of the surface sampling.
    """

    press_depth_m: float = 0.003
    clearance_m: float = 0.0
    sweep_theta_rad: float = 0.0
    num_sweep_theta: int = 5
    sweep_z_m: float = 0.0
    num_sweep_z: int = 3
    max_pieces: int = 16
    max_piece_vertices: int = 32
    threshold: float = 0.01
    max_pocket_fill: float = 0.1
    max_surface_deviation_m: float = 0.00025
    min_wall_m: float = 0.0005
    num_surface_samples: int = 2000
    seed: int = 0

    def __post_init__(self):
        _check("press_depth_m", self.press_depth_m, 0.0, 0.05, lo_open=True)
        _check("clearance_m", self.clearance_m, 0.0, 0.005)
        _check("sweep_theta_rad", self.sweep_theta_rad, 0.0, math.pi / 2)
        _check("num_sweep_theta", self.num_sweep_theta, 1, 65, integer=True)
        _check("sweep_z_m", self.sweep_z_m, 0.0, 0.05)
        _check("num_sweep_z", self.num_sweep_z, 1, 32, integer=True)
        _check("max_pieces", self.max_pieces, 1, 64, integer=True)
        _check("max_piece_vertices", self.max_piece_vertices, 8, 256, integer=True)
        _check("threshold", self.threshold, 0.01, 1.0)
        _check("max_pocket_fill", self.max_pocket_fill, 0.0, 1.0)
        _check("max_surface_deviation_m", self.max_surface_deviation_m, 1e-6, 0.01)
        _check("min_wall_m", self.min_wall_m, 0.0, 0.01)
        _check("num_surface_samples", self.num_surface_samples, 100, 100_000, integer=True)
        _check("seed", self.seed, 0, 2**31 - 1, integer=True)


class ImprintFinger(NamedTuple):
    """One imprint finger, all geometry in that finger's frame (metres).

    Attributes:
      mesh: the watertight imprint finger.
      pieces: convex pieces for simulation, each with at most `max_piece_vertices` vertices.
      report: plain-data dict (floats, ints, lists): frame, volumes, decomposition deviations.
    """

    mesh: trimesh.Trimesh
    pieces: tuple[trimesh.Trimesh, ...]
    report: dict


# ---------------------------------------------------------------------------------------------
# Poses and frames


def sweep_poses(spec: ImprintSpec) -> np.ndarray:
    """The swept poses (see the module docstring), nominal pose first, duplicates removed.

    Returns:
      (P, 2) float64 array of (theta_rad, withdrawal_m).
    """
    u = np.linspace(-1.0, 1.0, spec.num_sweep_theta) if spec.num_sweep_theta > 1 else np.zeros(1)
    poses = [(0.0, 0.0)]
    for j in range(1, spec.num_sweep_z + 1):
        s = j / spec.num_sweep_z
        for ui in u:
            poses.append((s * spec.sweep_theta_rad * ui, s * spec.sweep_z_m))
    out = []
    for p in poses:
        if not any(abs(p[0] - q[0]) < 1e-12 and abs(p[1] - q[1]) < 1e-12 for q in out):
            out.append(p)
    return np.asarray(out, dtype=np.float64)


def _rot_z(theta: float, about_xy: np.ndarray) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = about_xy - m[:2, :2] @ about_xy
    return m


def _part_to_finger(
    x_contact: float, grasp_y: float, length: float, tip_clearance: float
) -> np.ndarray:
    """4x4 map from the (possibly pre-rotated) part frame to the left-construction finger frame."""
    m = np.eye(4)
    m[:3, :3] = [[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]
    m[:3, 3] = [length + tip_clearance, -grasp_y, -x_contact]
    return m


def _volume(mesh: trimesh.Trimesh) -> float:
    return float(mesh.volume) if len(mesh.faces) else 0.0


def _to_manifold(mesh: trimesh.Trimesh):
    import manifold3d  # optional dependency

    return manifold3d.Manifold(
        mesh=manifold3d.Mesh(
            vert_properties=np.asarray(mesh.vertices, np.float32),
            tri_verts=np.asarray(mesh.faces, np.uint32),
        )
    )


def _from_manifold(manifold) -> trimesh.Trimesh:
    out = manifold.to_mesh()
    return trimesh.Trimesh(out.vert_properties[:, :3], out.tri_verts, process=False)


def _dilate(part: trimesh.Trimesh, clearance_m: float) -> trimesh.Trimesh:
    """Minkowski sum of the part with an icosphere of radius clearance_m (manifold3d)."""
    if clearance_m <= 0.0:
        return part.copy()
    sphere = trimesh.creation.icosphere(subdivisions=_SPHERE_SUBDIVISIONS, radius=clearance_m)
    return _from_manifold(_to_manifold(part).minkowski_sum(_to_manifold(sphere)))


def _clean(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Collapse sliver edges below _CLEAN_TOL_M (manifold3d simplify, surfaces move less).

    Coplanar faces of the swept copies leave sub-micrometre slivers in the boolean result; left
    in, trimesh's vertex merging (1e-8 m, e.g. on STL reload) could make the mesh non-manifold.
    """
    return _from_manifold(_to_manifold(mesh).simplify(_CLEAN_TOL_M))


def _check_part(part_mesh: trimesh.Trimesh) -> None:
    if not isinstance(part_mesh, trimesh.Trimesh) or len(part_mesh.faces) == 0:
        raise ValueError("part_mesh must be a non-empty trimesh.Trimesh")
    if not part_mesh.is_volume:
        raise ValueError("part_mesh must be a watertight volume (closed, consistently oriented)")
    zmin = float(part_mesh.bounds[0, 2])
    if abs(zmin) > 1e-6:
        raise ValueError(
            "part_mesh must rest on the table with its bottom at z = 0: its lowest z is "
            f"{zmin:.6g} m"
        )


def _check_blank(length, width, depth, tip_clearance, spec):
    for name, v, lo, hi in (
        ("length", length, 1e-3, 1.0),
        ("width", width, 1e-3, 1.0),
        ("depth", depth, 1e-3, 1.0),
        ("tip_clearance", tip_clearance, 0.0, 0.5),
    ):
        if not (isinstance(v, int | float) and math.isfinite(v) and lo <= v <= hi):
            raise ValueError(f"{name} = {v!r} m is out of range: allowed [{lo}, {hi}] m")
    if spec.press_depth_m > width - spec.min_wall_m:
        raise ValueError(
            f"imprint.press_depth_m = {spec.press_depth_m:.6g} m does not fit the blank: allowed "
            f"(0, width - min_wall_m] = (0, {width - spec.min_wall_m:.6g}] m"
        )


def _fit(tool_f: trimesh.Trimesh, blank: trimesh.Trimesh, length, width, depth, spec):
    """The tool inside the blank, and the walls it leaves (back, side, base), metres."""
    inside = trimesh.boolean.intersection([tool_f, blank], engine=_ENGINE)
    if _volume(inside) <= 0.0:
        return inside, None
    lo, hi = inside.bounds
    walls = {
        "back": float(lo[2] + width),
        "side": float(depth / 2 - max(-lo[1], hi[1])),
        "base": float(lo[0]),
    }
    return inside, walls


def _stage_cause(spec, stage: str, nominal: str) -> str:
    """What made a wall too thin, for the construction stage that found it."""
    if stage == "nominal":
        return nominal
    if stage == "clearance":
        return f"imprint.clearance_m = {spec.clearance_m:.6g} m is too large: the dilated part"
    return (
        f"the sweep (imprint.sweep_theta_rad = {spec.sweep_theta_rad:.6g}, "
        f"imprint.sweep_z_m = {spec.sweep_z_m:.6g}) cuts the blank through: the swept part"
    )


def _wall_error(walls, spec, stage: str, width, depth, length) -> str | None:
    need = spec.min_wall_m - _EPS_M
    if walls["side"] < need:
        span = depth - 2 * walls["side"]
        what = _stage_cause(spec, stage, f"depth = {depth:.6g} m is too small: the part's end")
        return (
            f"{what} spans {span * 1e3:.3f} mm laterally inside the blank, which needs depth >= "
            f"{(span + 2 * spec.min_wall_m) * 1e3:.3f} mm (walls of min_wall_m = "
            f"{spec.min_wall_m * 1e3:.3g} mm on each side)"
        )
    if walls["back"] < need:
        reach = width - walls["back"]
        what = _stage_cause(
            spec,
            stage,
            f"imprint.press_depth_m = {spec.press_depth_m:.6g} m is too large: the part",
        )
        return (
            f"{what} reaches {reach * 1e3:.3f} mm into the blank of width {width * 1e3:.3f} mm, "
            f"leaving less than min_wall_m = {spec.min_wall_m * 1e3:.3g} mm to the back face"
        )
    if walls["base"] < need:
        what = {
            "nominal": f"length = {length:.6g} m is too short for the part's height",
            "clearance": f"imprint.clearance_m = {spec.clearance_m:.6g} m is too large",
            "sweep": f"the sweep (imprint.sweep_theta_rad = {spec.sweep_theta_rad:.6g}, "
            f"imprint.sweep_z_m = {spec.sweep_z_m:.6g}) cuts the blank through",
        }[stage]
        return (
            f"{what}: the imprint comes within {walls['base'] * 1e3:.3f} mm of the finger base "
            f"(min_wall_m = {spec.min_wall_m * 1e3:.3g} mm)"
        )
    return None


# ---------------------------------------------------------------------------------------------
# Imprint mesh


def imprint_mesh(
    part_mesh: trimesh.Trimesh,
    *,
    length: float,
    width: float,
    depth: float,
    tip_clearance: float,
    spec: ImprintSpec,
    side: str = "left",
) -> tuple[trimesh.Trimesh, dict]:
    """The imprint finger mesh of one side, without decomposition.

    Args:
      part_mesh: the part (metres, bottom at z = 0, long axis x), a watertight trimesh.
      length: finger length base -> tip, metres.
      width: finger thickness along the closing axis, metres.
      depth: finger lateral size, metres.
      tip_clearance: tip height above the table at the grasp, metres.
      spec: the imprint settings.
      side: "left" (imprint of the part's -x end) or "right" (of its +x end).

    Returns:
      (mesh, report): the watertight imprint mesh in that finger's frame, and a plain-data dict
      with the frame (grasp point, x_contact, jaw distance, finger_to_part 4x4), the volumes
      (blank, finger, removed, nominal removed = part inside the blank with no clearance or sweep),
      the walls left and the number of swept poses.

    Raises:
      ValueError: bad side, a part that does not fit the blank, or a clearance or sweep that cuts
        the blank through; the message names the parameter.
    """
    if side not in ("left", "right"):
        raise ValueError(f"side = {side!r} is not allowed: choose 'left' or 'right'")
    _check_part(part_mesh)
    _check_blank(length, width, depth, tip_clearance, spec)

    lo, hi = part_mesh.bounds
    grasp = (lo[:2] + hi[:2]) / 2
    half_extent = float(hi[0] - lo[0]) / 2
    jaw_distance = 2 * (half_extent - spec.press_depth_m)
    if jaw_distance <= 0.0:
        raise ValueError(
            f"imprint.press_depth_m = {spec.press_depth_m:.6g} m is too large for the part: the "
            f"faces would cross; allowed (0, extent_x / 2) = (0, {half_extent:.6g}) m"
        )
    if float(hi[2]) <= tip_clearance + _EPS_M:
        raise ValueError(
            f"tip_clearance = {tip_clearance:.6g} m is too large: the part ({float(hi[2]):.6g} m "
            f"high) does not reach the finger; allowed [0, {float(hi[2]):.6g}) m"
        )
    x_contact = float(grasp[0]) - (half_extent - spec.press_depth_m)

    # The right finger is the left construction applied to the part turned 180 deg about g.
    pre = _rot_z(0.0 if side == "left" else math.pi, grasp)
    to_finger = _part_to_finger(x_contact, float(grasp[1]), length, tip_clearance)
    blank = trimesh.creation.box(bounds=[[0.0, -depth / 2, -width], [length, depth / 2, 0.0]])

    def place(mesh, theta, withdrawal):
        shift = np.eye(4)
        shift[0, 3] = withdrawal  # away from the (left-construction) finger, along +x
        out = mesh.copy()
        out.apply_transform(to_finger @ shift @ _rot_z(theta, grasp) @ pre)
        return out

    nominal = place(part_mesh, 0.0, 0.0)
    inside, walls = _fit(nominal, blank, length, width, depth, spec)
    if walls is None:
        raise ValueError(
            "the part does not enter the blank: check tip_clearance and imprint.press_depth_m"
        )
    err = _wall_error(walls, spec, "nominal", width, depth, length)
    if err:
        raise ValueError(err)
    nominal_removed = _volume(inside)

    dilated = _dilate(part_mesh, spec.clearance_m)
    if spec.clearance_m > 0.0:
        _, walls_c = _fit(place(dilated, 0.0, 0.0), blank, length, width, depth, spec)
        err = _wall_error(walls_c, spec, "clearance", width, depth, length)
        if err:
            raise ValueError(err)

    poses = sweep_poses(spec)
    copies = [place(dilated, float(t), float(w)) for t, w in poses]
    tool = copies[0] if len(copies) == 1 else trimesh.boolean.union(copies, engine=_ENGINE)
    _, walls_s = _fit(tool, blank, length, width, depth, spec)
    stage = "sweep" if len(poses) > 1 else "clearance"
    err = _wall_error(walls_s, spec, stage, width, depth, length)
    if err:
        raise ValueError(err)

    # Kept unprocessed: merging vertices at trimesh's 1e-8 tolerance can break manifold output.
    mesh = _clean(trimesh.boolean.difference([blank, tool], engine=_ENGINE))
    if not mesh.is_watertight or not mesh.is_volume:
        raise ValueError("the imprint boolean did not give a watertight volume (degenerate part?)")
    if mesh.body_count != 1:
        what = (
            "the sweep (imprint.sweep_theta_rad, imprint.sweep_z_m)"
            if len(poses) > 1
            else ("imprint.press_depth_m / imprint.clearance_m")
        )
        raise ValueError(f"{what} cuts the blank into {mesh.body_count} pieces")

    finger_to_part = np.linalg.inv(to_finger @ pre)
    blank_volume = length * width * depth
    report = {
        "side": side,
        "length_m": float(length),
        "width_m": float(width),
        "depth_m": float(depth),
        "tip_clearance_m": float(tip_clearance),
        "press_depth_m": spec.press_depth_m,
        "clearance_m": spec.clearance_m,
        "grasp_point_m": [float(grasp[0]), float(grasp[1])],
        "x_contact_m": x_contact,
        "jaw_distance_m": jaw_distance,
        "finger_to_part": finger_to_part.tolist(),
        "num_poses": len(poses),
        "blank_volume_m3": blank_volume,
        "volume_m3": _volume(mesh),
        "removed_volume_m3": blank_volume - _volume(mesh),
        "nominal_removed_volume_m3": nominal_removed,
        "walls_m": walls_s,
        "num_vertices": len(mesh.vertices),
        "num_faces": len(mesh.faces),
    }
    return mesh, report


# ---------------------------------------------------------------------------------------------
# Decomposition


def _farthest_point_subset(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of k points chosen greedily farthest from those already chosen."""
    centre = points.mean(axis=0)
    chosen = [int(np.argmax(np.linalg.norm(points - centre, axis=1)))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(dist))
        chosen.append(i)
        dist = np.minimum(dist, np.linalg.norm(points - points[i], axis=1))
    return np.asarray(chosen)


def _simplify_hull(hull: trimesh.Trimesh, max_vertices: int) -> trimesh.Trimesh:
    if len(hull.vertices) <= max_vertices:
        return hull
    idx = _farthest_point_subset(np.asarray(hull.vertices), max_vertices)
    return trimesh.convex.convex_hull(hull.vertices[idx])


def surface_distances(points: np.ndarray, mesh: trimesh.Trimesh, *, chunk: int = 256) -> np.ndarray:
    """Exact unsigned distance of each point to the surface of `mesh` (no rtree needed).

    Triangles are pruned per point with a bound that keeps the result exact: a triangle whose
    circumscribing ball around its centroid is farther than the point's nearest vertex is skipped.

    Args:
      points: (N, 3) points, metres.
      mesh: the surface.

    Returns:
      (N,) float64 distances, metres.
    """
    points = np.asarray(points, dtype=np.float64)
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    centroid = tri.mean(axis=1)
    radius = np.linalg.norm(tri - centroid[:, None], axis=2).max(axis=1)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    out = np.empty(len(points))
    for start in range(0, len(points), chunk):
        p = points[start : start + chunk]
        upper = np.sqrt(((p[:, None] - verts[None]) ** 2).sum(-1)).min(axis=1)
        lower = np.sqrt(((p[:, None] - centroid[None]) ** 2).sum(-1)) - radius[None]
        pi, ti = np.nonzero(lower <= upper[:, None] + 1e-12)
        closest = trimesh.triangles.closest_point(tri[ti], p[pi])
        d = np.linalg.norm(closest - p[pi], axis=1)
        best = np.full(len(p), np.inf)
        np.minimum.at(best, pi, d)
        out[start : start + chunk] = np.minimum(best, upper)
    return out


def _outer_surface_samples(pieces, num_samples: int, seed: int) -> np.ndarray:
    """Samples on the pieces' surfaces, less those on faces shared with a neighbouring piece.

    CoACD's pieces meet along cut planes with sub-micrometre gaps; their cut faces lie inside the
    decomposed solid and are no part of its boundary, so a sample within `_SHARED_FACE_TOL_M` of
    (or inside) another piece is dropped.
    """
    both = trimesh.util.concatenate(list(pieces))
    owner = np.concatenate([np.full(len(p.faces), i) for i, p in enumerate(pieces)])
    pts, face = trimesh.sample.sample_surface(both, num_samples, seed=seed)
    keep = np.ones(len(pts), dtype=bool)
    for j, p in enumerate(pieces):
        signed = np.einsum("nfk,fk->nf", pts[:, None] - p.triangles[None, :, 0], p.face_normals)
        near = signed.max(axis=1) <= _SHARED_FACE_TOL_M
        keep &= ~(near & (owner[face] != j))
    return pts[keep]


def decompose_imprint(
    mesh: trimesh.Trimesh, spec: ImprintSpec, *, removed_volume_m3: float | None = None
) -> tuple[tuple[trimesh.Trimesh, ...], dict]:
    """Convex decomposition of an imprint finger mesh, bounded and checked.

    Args:
      mesh: the watertight imprint finger (metres).
      spec: pieces/vertices bounds, CoACD threshold, fill bound, sampling settings.
      removed_volume_m3: volume of the imprint (blank minus finger); when given, the pieces'
        excess volume is also reported as a fraction of it and bounded by `max_pocket_fill`.

    Returns:
      (pieces, report): the convex pieces (each a watertight hull with at most
      `max_piece_vertices` vertices) and a dict with piece count, vertex counts, the union's
      volume, relative volume deviation, excess and missing volume, pocket fill and surface
      deviation (max/mean of pieces -> mesh and mesh -> pieces, metres).

    Raises:
      ValueError: more pieces than `max_pieces` (names max_pieces and threshold), pieces that
        fill more than `max_pocket_fill` of the imprint (names threshold), or pieces whose surface
        misses the mesh surface by more than `max_surface_deviation_m` (names
        max_piece_vertices).
    """
    import coacd  # optional dependency

    coacd.set_log_level("error")
    t0 = time.perf_counter()
    raw = coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int32)),
        threshold=spec.threshold,
        preprocess_mode="off",
        seed=spec.seed,
    )
    decomposition_s = time.perf_counter() - t0
    if len(raw) > spec.max_pieces:
        raise ValueError(
            f"imprint.max_pieces = {spec.max_pieces} is exceeded: the convex decomposition at "
            f"imprint.threshold = {spec.threshold} needs {len(raw)} pieces; raise max_pieces "
            f"(allowed [1, 64]) or threshold (allowed [0.01, 1])"
        )
    pieces = []
    raw_vertex_counts = []
    dropped_volume = 0.0
    for v, _ in raw:
        hull = trimesh.convex.convex_hull(np.asarray(v, np.float64))
        raw_vertex_counts.append(len(hull.vertices))
        hull = _simplify_hull(hull, spec.max_piece_vertices)
        if hull.volume < _MIN_PIECE_VOLUME_M3:  # slivers MuJoCo may reject; counted as missing
            dropped_volume += max(float(hull.volume), 0.0)
            continue
        pieces.append(hull)
    pieces = tuple(pieces)
    if not pieces:
        raise ValueError("the convex decomposition gave no piece of positive volume")

    union = pieces[0] if len(pieces) == 1 else trimesh.boolean.union(pieces, engine=_ENGINE)
    union_volume = _volume(union)
    mesh_volume = _volume(mesh)
    excess = trimesh.boolean.difference([union, mesh], engine=_ENGINE)
    missing = trimesh.boolean.difference([mesh, union], engine=_ENGINE)
    n = spec.num_surface_samples
    pts_pieces = _outer_surface_samples(pieces, n, spec.seed)
    pts_mesh, _ = trimesh.sample.sample_surface(mesh, n, seed=spec.seed + 1)
    d_pm = surface_distances(pts_pieces, mesh)
    d_mp = surface_distances(pts_mesh, union)
    report = {
        "num_pieces": len(pieces),
        "piece_vertex_counts": [len(p.vertices) for p in pieces],
        "raw_piece_vertex_counts": raw_vertex_counts,
        "num_dropped_pieces": len(raw) - len(pieces),
        "dropped_volume_m3": dropped_volume,
        "pieces_volume_m3": union_volume,
        "sum_piece_volumes_m3": float(sum(p.volume for p in pieces)),
        "volume_deviation": abs(union_volume - mesh_volume) / mesh_volume,
        "excess_volume_m3": _volume(excess),
        "missing_volume_m3": _volume(missing),
        "num_outer_surface_samples": len(pts_pieces),
        "surface_deviation_m": {
            "pieces_to_mesh_max": float(d_pm.max()),
            "pieces_to_mesh_mean": float(d_pm.mean()),
            "mesh_to_pieces_max": float(d_mp.max()),
            "mesh_to_pieces_mean": float(d_mp.mean()),
        },
        "decomposition_s": decomposition_s,
    }
    if removed_volume_m3 is not None and removed_volume_m3 > 0.0:
        fill = report["excess_volume_m3"] / removed_volume_m3
        report["pocket_fill_fraction"] = fill
        if fill > spec.max_pocket_fill:
            raise ValueError(
                f"the convex pieces fill {fill:.1%} of the imprint (imprint.max_pocket_fill = "
                f"{spec.max_pocket_fill}): lower imprint.threshold = {spec.threshold} (allowed "
                f"[0.01, 1]) or raise imprint.max_piece_vertices = {spec.max_piece_vertices}"
            )
    gap = report["surface_deviation_m"]["mesh_to_pieces_max"]
    if gap > spec.max_surface_deviation_m:
        raise ValueError(
            f"the convex pieces miss the imprint surface by up to {gap * 1e3:.3f} mm "
            f"(imprint.max_surface_deviation_m = {spec.max_surface_deviation_m * 1e3:.3g} mm): "
            f"raise imprint.max_piece_vertices = {spec.max_piece_vertices} (allowed [8, 256]) or "
            f"lower imprint.threshold = {spec.threshold} (allowed [0.01, 1])"
        )
    return pieces, report


# ---------------------------------------------------------------------------------------------
# Public entry points


def imprint_fingers(
    part_mesh: trimesh.Trimesh,
    *,
    length: float,
    width: float,
    depth: float,
    tip_clearance: float,
    spec: ImprintSpec = ImprintSpec(),
) -> tuple[ImprintFinger, ImprintFinger]:
    """Left and right imprint fingers of a part, with their convex decompositions.

    Args:
      part_mesh: the part (metres, bottom at z = 0, long axis x), a watertight trimesh.
      length: finger length base -> tip, metres.
      width: finger thickness along the closing axis (the imprint goes into it), metres.
      depth: finger lateral size, metres.
      tip_clearance: tip height above the table at the grasp, metres.
      spec: the imprint settings.

    Returns:
      (left, right) ImprintFinger: left holds the part's -x end, right its +x end, each in its
      own finger frame; report merges `imprint_mesh` and `decompose_imprint` reports.

    Raises:
      ValueError: see `imprint_mesh` and `decompose_imprint`; the message names the parameter.
    """
    fingers = []
    for side in ("left", "right"):
        mesh, report = imprint_mesh(
            part_mesh,
            length=length,
            width=width,
            depth=depth,
            tip_clearance=tip_clearance,
            spec=spec,
            side=side,
        )
        pieces, dreport = decompose_imprint(
            mesh, spec, removed_volume_m3=report["removed_volume_m3"]
        )
        fingers.append(ImprintFinger(mesh=mesh, pieces=pieces, report={**report, **dreport}))
    return fingers[0], fingers[1]


def simulation_geoms(finger: ImprintFinger) -> list[tuple[np.ndarray, np.ndarray]]:
    """The finger's convex pieces as MuJoCo mesh data, in the finger frame.

    Returns:
      One (vertices (V, 3) float32 metres, faces (F, 3) int32) pair per piece, V <= the spec's
      max_piece_vertices; add each as a <mesh> asset and a geom on the finger body.
    """
    return [
        (np.asarray(p.vertices, np.float32), np.asarray(p.faces, np.int32)) for p in finger.pieces
    ]


def export_stl(finger: ImprintFinger, path: str | Path) -> Path:
    """Write the finger's imprint mesh (finger frame, metres) as binary STL; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    finger.mesh.export(path, file_type="stl")
    return path
