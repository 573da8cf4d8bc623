"""Geometry: finger parameters -> primitive boxes (pure jnp), finger and part meshes (trimesh).

Conventions: metres, radians; quaternions wxyz; meshes are trimesh.Trimesh in metres with z up.

Part frame: origin on the table-contact face (z = 0 is the face resting on the table), centred in
x-y on the part's centre of mass, x along the part's long axis.

Finger frame: origin at the finger *base*, on the grasping face, laterally centred.

- x: along the finger, base -> tip (the tip is at x = length).
- z: the closing direction. The grasping face is z = 0 and the finger material lies at
  z in [-width, 0]; the part is on the +z side.
- y: lateral, |y| <= depth / 2.

The cut-out is a groove in the grasping face running along x over the whole finger length (the
"vertical" groove, `cuttilt` = 90 deg of the original framework: it grips upright features such as
the default lever's round bosses). `cuttilt` is fixed at 90 deg in this version because a tilted
groove cannot be an exact union of a fixed set of boxes. Every cut family maps to one general
trapezoid cross-section in the y-z plane (bottom half-widths `b1` (y < 0 side) and `b2`, depth `d`,
wall angles `beta1`, `beta2` from the z axis):

    z = 0     ----------+                  +----------      mouth: y = -m1 .. m2,
                         \\                /                        m_i = b_i + d tan(beta_i)
    z = -d                +------+------+                   bottom: y = -b1 .. b2

The tip chamfer is on the back face at the tip: it removes the wedge between the back face
z = -width and the plane through the tip edge point (x = length, z = -width + c), c =
chfdepth * width, that makes the angle chfangle with the back face; it starts at
x_c = length - c / tan(chfangle).

Primitive boxes: the designed finger (box minus groove prism minus chamfer wedge) is the exact union
of `NUM_FINGER_BOXES` = 7 boxes with the same topology for every design and cut family, so a batch
of different designs runs through one compiled MJX function (see `finger_boxes`).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
import trimesh

from mjxgrip import config as _config
from mjxgrip.config import ConfigError, FingerSpec, PartSpec

__all__ = [
    "CUT_FAMILIES",
    "FINGER_BOX_NAMES",
    "FINGER_FIELDS",
    "MIN_SECTION_M",
    "NUM_FINGER_BOXES",
    "PARAM_BOUNDS",
    "TUCK_HALF_SIZE_M",
    "FingerBoxes",
    "FingerParams",
    "Groove",
    "Part",
    "check_finger_params",
    "default_part_mesh",
    "detect_symmetry",
    "export_finger_stl",
    "finger_boxes",
    "finger_mesh",
    "finger_sanity",
    "finger_volume",
    "groove_trapezoid",
    "load_part",
    "primitive_union_mesh",
    "rotation_mismatch",
    "stable_poses",
    "stress_index",
    "volume_index",
]

log = logging.getLogger(__name__)

# The built-in default part: a steel lever, a tapered stadium plate (two round bosses of different
# radii joined by their common tangents). Its outline is not rotationally symmetric, so theta is
# observable by vision, and its round ends are where a flat finger fails: squeezed between flat
# jaws a round end neither centres laterally nor turns back to theta = 0, while a V-groove does
# both.
LEVER_BOSS_CENTERS_M = (-0.014, 0.014)
LEVER_BOSS_RADII_M = (0.005, 0.004)
LEVER_THICKNESS_M = 0.008
LEVER_SEGMENTS = 16


def default_part_mesh() -> trimesh.Trimesh:
    """The built-in default part (37 mm x 10 mm x 8 mm steel lever, 19.8 g), one convex hull.

    Its extents: 37 mm along x (boss centres 28 mm apart plus the radii 5 and 4 mm), 10 mm
    along y (the larger boss), 8 mm thick.

    Returns:
      A watertight convex trimesh in metres, bottom face at z = 0, long axis along x, with at most
      64 vertices (MJX convex collision cost grows with the vertex count).
    """
    angles = np.linspace(0.0, 2.0 * np.pi, LEVER_SEGMENTS, endpoint=False)
    pts = []
    for cx, r in zip(LEVER_BOSS_CENTERS_M, LEVER_BOSS_RADII_M, strict=True):
        pts.append(np.stack([cx + r * np.cos(angles), r * np.sin(angles)], axis=-1))
    pts = np.concatenate(pts)
    top = np.concatenate([pts, np.full((len(pts), 1), LEVER_THICKNESS_M)], axis=-1)
    bottom = np.concatenate([pts, np.zeros((len(pts), 1))], axis=-1)
    hull = trimesh.convex.convex_hull(np.concatenate([bottom, top]))
    return hull


# ---------------------------------------------------------------------------------------------
# Finger parameters

CUT_FAMILIES = ("flat", "v", "flat_v", "trapezoid")

FINGER_FIELDS = _config.FINGER_FIELDS

_DEG = math.pi / 180.0

# SI bounds per field (metres, radians, newtons, fractions), sized for 20-50 mm parts. The optimizer
# normalizes to [0, 1] with them; `check_finger_params` and `finger_sanity` enforce them.
PARAM_BOUNDS: dict[str, tuple[float, float]] = {
    "length": (0.010, 0.100),
    "width": (0.004, 0.030),
    "depth": (0.005, 0.050),
    "chfdepth": (0.0, 0.9),
    "chfangle": (10.0 * _DEG, 80.0 * _DEG),
    "cutdepth": (0.0, 0.015),
    "cutangle": (30.0 * _DEG, 150.0 * _DEG),
    "cutfill": (0.0, 1.0),
    "cutwidth": (0.0, 0.030),
    "wallangle1": (0.0, 75.0 * _DEG),
    "wallangle2": (0.0, 75.0 * _DEG),
    "tcpoffset": (0.0, 0.090),
    "jawdist": (0.0, 0.100),
    "stroke": (0.001, 0.200),
    "force": (0.0, 200.0),
}

# field -> (FingerSpec key, SI -> spec unit factor, spec unit)
SPEC_KEYS: dict[str, tuple[str, float, str]] = {
    "length": ("length_mm", 1e3, "mm"),
    "width": ("width_mm", 1e3, "mm"),
    "depth": ("depth_mm", 1e3, "mm"),
    "chfdepth": ("chfdepth", 1.0, ""),
    "chfangle": ("chfangle_deg", 1.0 / _DEG, "deg"),
    "cutdepth": ("cutdepth_mm", 1e3, "mm"),
    "cutangle": ("cutangle_deg", 1.0 / _DEG, "deg"),
    "cutfill": ("cutfill", 1.0, ""),
    "cutwidth": ("cutwidth_mm", 1e3, "mm"),
    "wallangle1": ("wallangle1_deg", 1.0 / _DEG, "deg"),
    "wallangle2": ("wallangle2_deg", 1.0 / _DEG, "deg"),
    "tcpoffset": ("tcpoffset_mm", 1e3, "mm"),
    "jawdist": ("jawdist_mm", 1e3, "mm"),
    "stroke": ("stroke_mm", 1e3, "mm"),
    "force": ("force_n", 1.0, "N"),
}

# Float32 rounding slack of the bounds check (a bound written in degrees or mm, converted to SI and
# rounded to float32, must still pass).
_BOUND_RTOL = 1e-6


def bound_slack(field: str) -> float:
    lo, hi = PARAM_BOUNDS[field]
    return _BOUND_RTOL * max(abs(lo), abs(hi))


# Half-size of a degenerate box (a flat finger's walls and faces, a missing chamfer): it is tucked
# into the centre of the back box, so it never creates contacts. A box is degenerate when one of its
# half-sizes is below this, i.e. features thinner than 20 um are dropped.
TUCK_HALF_SIZE_M = 1e-5
# Least material left under the groove at the tip (width * (1 - chfdepth) - groove depth): keeps
# the tip box a real box, so the union of the boxes stays the designed finger.
MIN_SECTION_M = 1e-4


class FingerParams(NamedTuple):
    """The finger design: a pytree of float32 arrays of one common batch shape, SI units.

    Attributes:
      length: base to tip along x [m].
      width: thickness along the closing axis z; the groove goes into it [m].
      depth: lateral size along y [m].
      chfdepth: tip chamfer on the back face, as a fraction 0..1 of `width`.
      chfangle: angle of the chamfer plane with the back face [rad].
      cutdepth: groove depth into the grasping face, 0 = flat finger [m].
      cutangle: opening angle of the V ("v", "flat_v") [rad].
      cutfill: "flat_v": fraction of the V filled from the apex; flat bottom at depth
        cutdepth * (1 - cutfill).
      cutwidth: "trapezoid": width of the flat bottom [m].
      wallangle1: "trapezoid": wall on the y < 0 side, from the closing axis z (0 = parallel to
        z) [rad].
      wallangle2: "trapezoid": wall on the y > 0 side [rad].
      tcpoffset: distance from the tip back to the grasp point (TCP) along x [m].
      jawdist: jaw distance when fully closed [m].
      stroke: opening range [m].
      force: gripping force, the actuator force limit [N].

    Bounds are in `PARAM_BOUNDS`; `check_finger_params` / `finger_sanity` tell whether a design is
    sane for a cut family.
    """

    length: Any
    width: Any
    depth: Any
    chfdepth: Any
    chfangle: Any
    cutdepth: Any
    cutangle: Any
    cutfill: Any
    cutwidth: Any
    wallangle1: Any
    wallangle2: Any
    tcpoffset: Any
    jawdist: Any
    stroke: Any
    force: Any

    @classmethod
    def from_spec(cls, spec: FingerSpec) -> FingerParams:
        """The nominal parameters of a `FingerSpec` (mm, deg, N) as scalar float32 NumPy arrays
        (SI): host constants, so that building them runs nothing on a device (on a GPU every
        eager jnp operation is compiled on its own) and a trace takes them as constants."""
        values = {}
        for field in FINGER_FIELDS:
            key, factor, _ = SPEC_KEYS[field]
            values[field] = np.asarray(getattr(spec, key) / factor, dtype=np.float32)
        return cls(**values)

    def to_spec_dict(self, cut: str | None = None) -> dict[str, Any]:
        """Back to `FingerSpec` keys and units (mm, deg, N), for reports (host side).

        Args:
          cut: if given, added as the "cut" key.

        Returns:
          {spec key: float} for scalar params, {spec key: nested list} for batched ones, rounded
          to 7 significant digits (float32 precision).
        """
        out: dict[str, Any] = {} if cut is None else {"cut": cut}
        for field in FINGER_FIELDS:
            key, factor, _ = SPEC_KEYS[field]
            value = np.asarray(getattr(self, field), dtype=np.float64) * factor
            # float32 holds ~7 significant digits: report those, not the binary rounding noise.
            rounded = np.vectorize(lambda v: float(f"{v:.7g}"), otypes=[np.float64])(value)
            out[key] = float(rounded) if value.ndim == 0 else rounded.tolist()
        return out


class Groove(NamedTuple):
    """The general trapezoid groove cross-section every cut family maps to (SI, batch shape).

    Attributes:
      b1: bottom half-width on the y < 0 side [m].
      b2: bottom half-width on the y > 0 side [m].
      d: depth of the flat bottom below the grasping face [m] (0 = no groove).
      beta1: y < 0 wall angle from the closing axis z [rad].
      beta2: y > 0 wall angle from the closing axis z [rad].
    """

    b1: Any
    b2: Any
    d: Any
    beta1: Any
    beta2: Any


def _check_cut(cut: str) -> None:
    if cut not in CUT_FAMILIES:
        raise ValueError(f"finger.cut = {cut!r} is not allowed: choose one of {list(CUT_FAMILIES)}")


def groove(params: FingerParams, cut: str, xp) -> Groove:
    _check_cut(cut)
    zero = xp.zeros_like(params.length)
    if cut == "flat":
        return Groove(zero, zero, zero, zero, zero)
    if cut == "v":
        half = params.cutangle / 2
        return Groove(zero, zero, params.cutdepth + zero, half + zero, half + zero)
    if cut == "flat_v":
        half = params.cutangle / 2
        b = params.cutdepth * params.cutfill * xp.tan(half)
        d = params.cutdepth * (1 - params.cutfill)
        return Groove(b + zero, b + zero, d + zero, half + zero, half + zero)
    b = params.cutwidth / 2
    return Groove(
        b + zero,
        b + zero,
        params.cutdepth + zero,
        params.wallangle1 + zero,
        params.wallangle2 + zero,
    )


def groove_trapezoid(params: FingerParams, cut: str) -> Groove:
    """The groove of any cut family as the general trapezoid (pure jnp, batch shape of params).

    "flat": no groove (d = 0). "v": b = 0, d = cutdepth, beta = cutangle / 2. "flat_v": the V
    filled from the apex by cutfill: d = cutdepth * (1 - cutfill), b = cutdepth * cutfill *
    tan(cutangle / 2). "trapezoid": b = cutwidth / 2, d = cutdepth, beta1/2 = wallangle1/2.
    """
    return groove(params, cut, jnp)


def chamfer_terms(params: FingerParams, xp):
    """(c, x_c): chamfer height on the back face at the tip [m], chamfer start along x [m]."""
    c = params.chfdepth * params.width
    x_c = params.length - c / xp.tan(params.chfangle)
    return c, x_c


class _Condition(NamedTuple):
    field: str  # the FingerParams field the message names
    ok: Any  # bool array, batch shape
    lhs: Any  # the constraint is lhs <= rhs (SI)
    rhs: Any
    what: str  # what lhs and rhs are, and why


def _geometric_conditions(params: FingerParams, cut: str, xp) -> list[_Condition]:
    """The sanity conditions beyond the per-field bounds, each as lhs <= rhs (SI)."""
    g = groove(params, cut, xp)
    c, x_c = chamfer_terms(params, xp)
    w, phi = params.width, params.chfangle
    half_depth = params.depth / 2
    conds = []

    def add(field, lhs, rhs, what, strict=False):
        ok = lhs < rhs if strict else lhs <= rhs
        conds.append(_Condition(field, ok, lhs, rhs, what))

    add(
        "tcpoffset",
        params.tcpoffset,
        params.length,
        "the grasp point must lie on the finger: tcpoffset < length",
        strict=True,
    )
    add(
        "cutdepth",
        g.d + MIN_SECTION_M,
        w - c,
        "the groove must be shallower than the thickness left after the chamfer: groove depth "
        f"+ {MIN_SECTION_M * 1e3:g} mm <= width * (1 - chfdepth)",
    )
    for i, (b, beta) in enumerate(((g.b1, g.beta1), (g.b2, g.beta2)), start=1):
        sin_b = xp.sin(beta)
        add(
            "cutdepth",
            g.d * (1 + sin_b**2),
            w - c,
            f"the groove wall {i} box (thickness d sin(beta)) reaches d * (1 + sin(beta)^2) below "
            "the grasping face and must stay above the chamfer: groove depth * "
            f"(1 + sin(wall angle {i})^2) <= width * (1 - chfdepth)",
        )
        mouth = b + g.d * xp.tan(beta)
        field = {"v": "cutangle", "flat_v": "cutangle", "trapezoid": "cutwidth"}.get(cut, "depth")
        add(
            field,
            mouth + g.d * sin_b * xp.cos(beta),
            half_depth,
            f"the groove mouth on side {i} plus its wall box overhang d sin(beta) cos(beta) must "
            "stay within the finger: mouth half-width + overhang <= depth / 2",
        )
    has_chamfer = c > 0
    zero = xp.zeros_like(c)
    add(
        "chfdepth",
        xp.where(has_chamfer, c * (1 + xp.cos(phi) ** 2), zero),
        xp.where(has_chamfer, w - g.d, w),
        "the chamfer box (thickness c cos(chfangle)) reaches c * (1 + cos(chfangle)^2) above the "
        "back face and must stay below the groove bottom: width * chfdepth * "
        "(1 + cos(chfangle)^2) <= width - groove depth",
    )
    add(
        "chfdepth",
        xp.where(has_chamfer, c * xp.sin(phi) * xp.cos(phi), zero),
        xp.where(has_chamfer, x_c, params.length),
        "the chamfer must fit the finger length: its box reaches back c sin(chfangle) "
        "cos(chfangle) before the chamfer start x_c = length - c / tan(chfangle), which must stay "
        ">= 0",
    )
    return conds


def finger_sanity(params: FingerParams, cut: str) -> jnp.ndarray:
    """Whether each design is sane for `cut` (traceable; for the optimizer's penalties).

    The same conditions as `check_finger_params`: finite, within `PARAM_BOUNDS`, and the
    geometric conditions that keep the 7 primitive boxes the exact finger.

    Args:
      params: FingerParams of any batch shape.
      cut: cut family (static).

    Returns:
      bool array of the batch shape.
    """
    ok = jnp.ones(jnp.shape(params.length), dtype=bool)
    for field in FINGER_FIELDS:
        lo, hi = PARAM_BOUNDS[field]
        v = jnp.asarray(getattr(params, field))
        slack = bound_slack(field)
        ok = ok & jnp.isfinite(v) & (v >= lo - slack) & (v <= hi + slack)
    for cond in _geometric_conditions(params, cut, jnp):
        ok = ok & cond.ok
    return ok


def _fmt(field: str, value_si: float) -> str:
    key, factor, unit = SPEC_KEYS[field]
    unit_si = {"mm": "m", "deg": "rad", "N": "N", "": ""}[unit]
    si = f"{value_si:.6g} {unit_si}".rstrip()
    return f"{si} (finger.{key} = {value_si * factor:.6g})"


def _where(index: tuple[int, ...]) -> str:
    return f" at batch index {index}" if index else ""


def check_finger_params(params: FingerParams, cut: str) -> None:
    """Raise a clear ValueError if any design in `params` is not sane for `cut` (host side).

    Works on numpy or jax arrays of any batch shape. Checks, in order: every field finite; every
    field within `PARAM_BOUNDS`; tcpoffset < length; the groove shallower than the thickness left
    after the chamfer (by at least `MIN_SECTION_M`); and the conditions that keep the overhanging
    wall and chamfer boxes of `finger_boxes` inside the material (wall box bottom above the
    chamfer, groove mouth plus wall box overhang within depth / 2, chamfer box top below the
    groove bottom, chamfer box within the finger length).

    Raises:
      ValueError: naming the field, the offending value (and batch index) and the allowed range.
    """
    _check_cut(cut)
    arrays = {}
    shape = np.shape(np.asarray(params.length))
    for field in FINGER_FIELDS:
        v = np.asarray(getattr(params, field), dtype=np.float64)
        try:
            v = np.broadcast_to(v, shape)
        except ValueError:
            raise ValueError(
                f"FingerParams.{field} has shape {v.shape}, but length has shape {shape}: all "
                "fields need one common batch shape"
            ) from None
        arrays[field] = v
    for field, v in arrays.items():
        bad = ~np.isfinite(v)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"FingerParams.{field} = {v[idx]}{_where(idx)} is not finite: allowed "
                f"[{PARAM_BOUNDS[field][0]:.6g}, {PARAM_BOUNDS[field][1]:.6g}]"
            )
    for field, v in arrays.items():
        lo, hi = PARAM_BOUNDS[field]
        bad = (v < lo - bound_slack(field)) | (v > hi + bound_slack(field))
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"FingerParams.{field} = {_fmt(field, v[idx])}{_where(idx)} is out of bounds: "
                f"allowed [{_fmt(field, lo)}, {_fmt(field, hi)}]"
            )
    p = FingerParams(**arrays)
    for cond in _geometric_conditions(p, cut, np):
        ok = np.broadcast_to(cond.ok, shape)
        if not ok.all():
            idx = tuple(int(i) for i in np.argwhere(~ok)[0])
            lhs = float(np.broadcast_to(cond.lhs, shape)[idx])
            rhs = float(np.broadcast_to(cond.rhs, shape)[idx])
            value = arrays[cond.field][idx]
            raise ValueError(
                f"FingerParams.{cond.field} = {_fmt(cond.field, value)}{_where(idx)} makes an "
                f"insane '{cut}' finger: {cond.what}; here {lhs * 1e3:.6g} mm vs allowed <= "
                f"{rhs * 1e3:.6g} mm"
            )


# ---------------------------------------------------------------------------------------------
# Primitive boxes

NUM_FINGER_BOXES = 7
FINGER_BOX_NAMES = ("back", "tip", "chamfer", "wall_left", "wall_right", "face_left", "face_right")


class FingerBoxes(NamedTuple):
    """The finger as `NUM_FINGER_BOXES` boxes in the finger frame (float32, SI).

    Attributes:
      half_size: (..., 7, 3) box half-sizes [m] (MuJoCo box `size`).
      pos: (..., 7, 3) box centres [m].
      quat: (..., 7, 4) box orientations, wxyz.
      rbound: (..., 7) bounding-sphere radii [m] (MuJoCo `geom_rbound` of a box = |half_size|).
    """

    half_size: Any
    pos: Any
    quat: Any
    rbound: Any


def _quat_axis(angle, axis: int):
    """wxyz quaternions of a rotation by `angle` about the coordinate axis `axis`."""
    h = angle / 2
    zero = jnp.zeros_like(h)
    comps = [jnp.cos(h), zero, zero, zero]
    comps[1 + axis] = jnp.sin(h)
    return jnp.stack(comps, axis=-1)


def finger_boxes(params: FingerParams, cut: str) -> FingerBoxes:
    """The fixed set of 7 boxes whose union is the designed finger (pure jnp, jit/vmap-able).

    Boxes ("back", "tip", "chamfer", "wall_left", "wall_right", "face_left", "face_right"), with
    c = chfdepth * width, x_c the chamfer start, d the groove depth, m1/m2 the groove mouth
    half-widths, beta1/beta2 the wall angles:

    - back: x in [0, x_c], z in [-width, -d], full y.
    - tip: x in [x_c, length], z in [-width + c, -d], full y.
    - chamfer: rotated about y, one face on the chamfer plane segment, thickness c cos(chfangle):
      covers the triangle between the chamfer plane, x = x_c and z = -width + c.
    - wall_left / wall_right: rotated about x, one face on the groove wall, full length,
      thickness d sin(beta): covers the triangle between the wall, z = -d and the mouth.
    - face_left / face_right: y from the groove mouth to -+depth / 2, z in [-d, 0], full length.

    The overhanging corners of the rotated boxes stay inside the material for every sane design
    (see `check_finger_params`). Degenerate boxes (any half-size below `TUCK_HALF_SIZE_M`: the flat
    finger's walls and faces, a missing chamfer, vertical trapezoid walls) are tucked into the
    centre of the back box with half-size `TUCK_HALF_SIZE_M`, so they never create contacts.

    Args:
      params: FingerParams of batch shape B (float32).
      cut: cut family (static), one of `CUT_FAMILIES`.

    Returns:
      FingerBoxes with half_size (*B, 7, 3), pos (*B, 7, 3), quat (*B, 7, 4), rbound (*B, 7).
    """
    params = FingerParams(*(jnp.asarray(v, dtype=jnp.float32) for v in params))
    g = groove(params, cut, jnp)
    c, x_c = chamfer_terms(params, jnp)
    length, w, dep = params.length, params.width, params.depth
    phi = params.chfangle
    d = g.d
    zero = jnp.zeros_like(length)
    m1 = g.b1 + d * jnp.tan(g.beta1)
    m2 = g.b2 + d * jnp.tan(g.beta2)

    def vec(x, y, z):
        return jnp.stack(jnp.broadcast_arrays(x, y, z), axis=-1)

    ident = _quat_axis(zero, 0)
    half, pos, quat = [], [], []

    # back and tip: axis-aligned, full y, below the groove bottom.
    half.append(vec(x_c / 2, dep / 2, (w - d) / 2))
    pos.append(vec(x_c / 2, zero, -(w + d) / 2))
    quat.append(ident)
    half.append(vec((length - x_c) / 2, dep / 2, (w - c - d) / 2))
    pos.append(vec((length + x_c) / 2, zero, (-w + c - d) / 2))
    quat.append(ident)

    # chamfer: local x along the chamfer segment (x_c, -w) -> (length, -w + c), local z along its
    # normal n = (-sin phi, 0, cos phi) into the material: a rotation by -phi about y.
    t = c * jnp.cos(phi)
    s = c / jnp.sin(phi)
    half.append(vec(s / 2, dep / 2, t / 2))
    pos.append(
        vec((x_c + length) / 2 - jnp.sin(phi) * t / 2, zero, -w + c / 2 + jnp.cos(phi) * t / 2)
    )
    quat.append(_quat_axis(-phi, 1))

    # walls: local y along the wall, local z along its normal, full length along x. The wall
    # segment runs from the bottom corner (-+b, -d) to the mouth (-+m, 0); the box grows from it by
    # t = d sin(beta) along the normal into the material, n = (0, -+cos beta, -sin beta).
    for sign, b, m, beta in ((-1.0, g.b1, m1, g.beta1), (1.0, g.b2, m2, g.beta2)):
        tw = d * jnp.sin(beta)
        sw = d / jnp.cos(beta)
        half.append(vec(length / 2, sw / 2, tw / 2))
        pos.append(
            vec(
                length / 2,
                sign * ((b + m) / 2 + jnp.cos(beta) * tw / 2),
                -d / 2 - jnp.sin(beta) * tw / 2,
            )
        )
        quat.append(_quat_axis(sign * (jnp.pi / 2 - beta), 0))

    # faces: the grasping face beside the groove.
    for sign, m in ((-1.0, m1), (1.0, m2)):
        half.append(vec(length / 2, (dep / 2 - m) / 2, d / 2))
        pos.append(vec(length / 2, sign * (dep / 2 + m) / 2, -d / 2))
        quat.append(ident)

    half_size = jnp.stack(half, axis=-2)
    pos = jnp.stack(pos, axis=-2)
    quat = jnp.stack(quat, axis=-2)

    # Tuck degenerate boxes into the centre of the back box (which every sane design has).
    real = jnp.all(half_size >= TUCK_HALF_SIZE_M, axis=-1, keepdims=True)
    real = real.at[..., 0, :].set(True)
    half_size = jnp.where(real, half_size, jnp.full_like(half_size, TUCK_HALF_SIZE_M))
    pos = jnp.where(real, pos, pos[..., :1, :])
    quat = jnp.where(real, quat, ident[..., None, :])
    rbound = jnp.linalg.norm(half_size, axis=-1)
    return FingerBoxes(half_size, pos, quat, rbound)


# ---------------------------------------------------------------------------------------------
# Volume and stress


def finger_volume(params: FingerParams, cut: str) -> jnp.ndarray:
    """Exact volume of the designed finger [m^3] (pure jnp, batch shape of params).

    V = length * width * depth - length * (groove cross-section) - depth * (chamfer triangle); the
    two cuts never overlap in a sane design (the groove stays above the chamfer).
    """
    g = groove(params, cut, jnp)
    c, _ = chamfer_terms(params, jnp)
    groove_area = g.d * (g.b1 + g.b2) + 0.5 * g.d**2 * (jnp.tan(g.beta1) + jnp.tan(g.beta2))
    chamfer_area = 0.5 * c**2 / jnp.tan(params.chfangle)
    blank = params.length * params.width * params.depth
    return blank - params.length * groove_area - params.depth * chamfer_area


def volume_index(params: FingerParams, cut: str, limit_m3) -> jnp.ndarray:
    """Volume index 1 - V / V_limit (pure jnp, batch shape); lower = more material."""
    return 1.0 - finger_volume(params, cut) / limit_m3


def stress_index(params: FingerParams, cut: str, limit_pa: float = 25e6) -> jnp.ndarray:
    """Cantilever stress index 1 - sigma_max / limit (pure jnp, batch shape); < 0 = overstressed.

    The finger is a cantilever clamped at its base (x = 0), loaded by `force` in the closing
    direction at the TCP, x_tcp = length - tcpoffset. The bending stress at section x is
    sigma(x) = 6 (x_tcp - x) F / (depth h(x)^2) for x in [0, x_tcp]. Approximation: the section
    is taken as a rectangle depth x h(x), with h(x) the thickness under the groove bottom,
    h(x) = width - d - (chamfer removed at x) — the material beside the groove is ignored, which
    makes the estimate conservative. sigma_max is exact for this model: on [0, x_c] h is constant
    so the maximum is at the base; on the chamfer, h(x) = a + u tan(chfangle) with u = x_tcp - x
    and a = h(x_tcp), so sigma ~ u / (a + u tan)^2 peaks at u = a / tan(chfangle) (clipped to the
    chamfered span).

    Args:
      params: FingerParams, batch shape B.
      cut: cut family (static).
      limit_pa: material stress limit [Pa] (25 MPa: printed plastic).

    Returns:
      (*B,) float32 index.
    """
    g = groove(params, cut, jnp)
    c, x_c = chamfer_terms(params, jnp)
    tan_phi = jnp.tan(params.chfangle)
    x_tcp = params.length - params.tcpoffset
    h0 = params.width - g.d

    def sigma(x):
        h = h0 - jnp.clip((x - x_c) * tan_phi, 0.0, c)
        return 6.0 * jnp.maximum(x_tcp - x, 0.0) * params.force / (params.depth * h**2)

    a = h0 - jnp.clip((x_tcp - x_c) * tan_phi, 0.0, c)
    u_star = jnp.clip(a / tan_phi, 0.0, jnp.maximum(x_tcp - x_c, 0.0))
    sigma_max = jnp.maximum(sigma(jnp.zeros_like(x_tcp)), sigma(x_tcp - u_star))
    return 1.0 - sigma_max / limit_pa


# ---------------------------------------------------------------------------------------------
# Finger meshes (host side)

_MESH_EPS_M = 1e-3  # how far the cutting solids reach past the blank, so no faces are coplanar


def _scalar_params(params: FingerParams) -> FingerParams:
    values = []
    for field, v in zip(FINGER_FIELDS, params, strict=True):
        a = np.asarray(v, dtype=np.float64)
        if a.ndim != 0:
            raise ValueError(
                f"FingerParams.{field} has shape {a.shape}: meshes take one design of scalars "
                "(index the batch first)"
            )
        values.append(float(a))
    return FingerParams(*values)


def _union(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    if len(meshes) == 1:
        return meshes[0]
    return trimesh.boolean.union(meshes, engine="manifold")


def finger_mesh(params: FingerParams, cut: str) -> trimesh.Trimesh:
    """The designed finger by exact CSG: blank box minus groove prism minus chamfer wedge.

    Args:
      params: one design (scalar fields); checked with `check_finger_params`.
      cut: cut family.

    Returns:
      A watertight trimesh in the finger frame, metres.
    """
    check_finger_params(params, cut)
    p = _scalar_params(params)
    g = groove(p, cut, np)
    c, x_c = chamfer_terms(p, np)
    length, w, dep = p.length, p.width, p.depth
    e = _MESH_EPS_M
    blank = trimesh.creation.box(
        extents=(length, dep, w),
        transform=trimesh.transformations.translation_matrix((length / 2, 0.0, -w / 2)),
    )
    cutters = []
    if g.d > 0:
        # The trapezoid, its walls extended by e above the grasping face, extruded past both ends.
        m1 = g.b1 + (g.d + e) * np.tan(g.beta1)
        m2 = g.b2 + (g.d + e) * np.tan(g.beta2)
        yz = [(-g.b1, -g.d), (g.b2, -g.d), (m2, e), (-m1, e)]
        pts = [(x, y, z) for x in (-e, length + e) for y, z in yz]
        cutters.append(trimesh.convex.convex_hull(np.array(pts)))
    if c > 0:
        phi = p.chfangle
        xz = [
            (x_c - e * np.cos(phi), -w - e * np.sin(phi)),
            (length + e * np.cos(phi), -w + c + e * np.sin(phi)),
            (length + 2 * e + c, -w - 2 * e - c),
        ]
        pts = [(x, y, z) for y in (-dep / 2 - e, dep / 2 + e) for x, z in xz]
        cutters.append(trimesh.convex.convex_hull(np.array(pts)))
    if not cutters:
        return blank
    mesh = trimesh.boolean.difference([blank, *cutters], engine="manifold")
    if not mesh.is_watertight:  # pragma: no cover - manifold output is always closed
        raise RuntimeError("finger_mesh: CSG result is not watertight")
    return mesh


def primitive_union_mesh(params: FingerParams, cut: str) -> trimesh.Trimesh:
    """The boolean union of the 7 boxes of `finger_boxes` (one design), metres, finger frame."""
    _scalar_params(params)
    boxes = finger_boxes(params, cut)
    half = np.asarray(boxes.half_size, dtype=np.float64)
    pos = np.asarray(boxes.pos, dtype=np.float64)
    quat = np.asarray(boxes.quat, dtype=np.float64)
    meshes = []
    for i in range(NUM_FINGER_BOXES):
        transform = trimesh.transformations.quaternion_matrix(quat[i])
        transform[:3, 3] = pos[i]
        meshes.append(trimesh.creation.box(extents=2 * half[i], transform=transform))
    return _union(meshes)


def export_finger_stl(
    params: FingerParams, cut: str, path: str | Path, *, units: str = "m"
) -> Path:
    """Write `finger_mesh(params, cut)` as a binary STL.

    Args:
      params: one design (scalar fields).
      cut: cut family.
      path: output file.
      units: "m" (the finger frame as is) or "mm" (scaled by 1000, as CAD tools expect).

    Returns:
      The path written.
    """
    scales = {"m": 1.0, "mm": 1e3}
    if units not in scales:
        raise ValueError(f"export_finger_stl: units = {units!r} is not allowed: choose 'm' or 'mm'")
    mesh = finger_mesh(params, cut).copy()
    mesh.apply_scale(scales[units])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path, file_type="stl")
    return path


# ---------------------------------------------------------------------------------------------
# Parts

# metres per unit of a mesh file (part.units)
PART_UNIT_SCALES = {"m": 1.0, "mm": 1e-3, "in": 0.0254}
_UNIT_SCALES = PART_UNIT_SCALES
PART_SIZE_RANGE_M = (1e-3, 1.0)
# Largest allowed |volume(union of hulls) - volume(mesh)| / volume(mesh) of a decomposition.
MAX_HULL_VOLUME_DEVIATION = 0.1
# CoACD settings of `load_part` (its defaults, but a fixed seed); tests pass cheaper ones.
COACD_DEFAULTS: dict[str, Any] = {
    "threshold": 0.05,
    "resolution": 2000,
    "mcts_iterations": 150,
    "mcts_nodes": 20,
    "mcts_max_depth": 3,
    "preprocess_mode": "off",
    "seed": 0,
}


class Part(NamedTuple):
    """A part to grasp, in its part frame (metres, resting pose, lowest face at z = 0, centred in
    x-y on its centre of mass, long axis along x).

    Attributes:
      mesh: the watertight part mesh.
      hulls: convex pieces (MJX collides them), each with <= max_hull_vertices vertices.
      name: "default_lever" or the mesh file's stem.
      volume_deviation: (volume of the union of the hulls - volume of the mesh) / volume of the
        mesh; 0 for a convex part.
    """

    mesh: trimesh.Trimesh
    hulls: tuple[trimesh.Trimesh, ...]
    name: str
    volume_deviation: float = 0.0


def _reduce_hull(points: np.ndarray, max_vertices: int) -> trimesh.Trimesh:
    """Convex hull of `points`, thinned to <= max_vertices by farthest-point vertex sampling."""
    hull = trimesh.convex.convex_hull(np.asarray(points, dtype=np.float64))
    v = np.asarray(hull.vertices)
    if len(v) <= max_vertices:
        return hull
    chosen = [int(np.argmax(np.linalg.norm(v - v.mean(axis=0), axis=1)))]
    dist = np.linalg.norm(v - v[chosen[0]], axis=1)
    for _ in range(max_vertices - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(v - v[nxt], axis=1))
    return trimesh.convex.convex_hull(v[chosen])


def _solid_angles(triangles: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Solid angle [sr] of each triangle (n, 3, 3) seen from `origin` (van Oosterom-Strackee)."""
    r = triangles - origin
    a, b, c = r[:, 0], r[:, 1], r[:, 2]
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    num = np.einsum("ij,ij->i", a, np.cross(b, c))
    den = (
        la * lb * lc
        + np.einsum("ij,ij->i", a, b) * lc
        + np.einsum("ij,ij->i", a, c) * lb
        + np.einsum("ij,ij->i", b, c) * la
    )
    return np.abs(2.0 * np.arctan2(num, den))


def stable_poses(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Stable resting faces of a solid and their quasi-static probabilities.

    Each face (facet) of the convex hull catches the drop directions in its solid angle seen from
    the centre of mass; a facet over which the centre of mass does not project topples over the
    boundary edge that the projection lies farthest beyond, until a stable facet is reached.
    (trimesh.poses.compute_stable_poses does the same but needs networkx.)

    Args:
      mesh: a watertight trimesh.

    Returns:
      normals: (K, 3) outward unit normals of the stable facets (the table normal is -normal).
      probs: (K,) their probabilities, summing to 1, in decreasing order.
    """
    com = np.asarray(mesh.center_mass, dtype=np.float64)
    hull = mesh.convex_hull
    tri_facet = np.arange(len(hull.faces))
    for k, faces in enumerate(hull.facets):
        tri_facet[faces] = len(hull.faces) + k
    _, tri_facet = np.unique(tri_facet, return_inverse=True)
    num_facets = int(tri_facet.max()) + 1
    normals = np.zeros((num_facets, 3))
    normals[tri_facet] = hull.face_normals
    verts = np.asarray(hull.vertices)
    # Boundary edges of each facet, and the facet across each edge.
    across: dict[tuple[int, int], list[int]] = {}
    for t, face in enumerate(hull.faces):
        for i in range(3):
            edge = tuple(sorted((int(face[i]), int(face[(i + 1) % 3]))))
            across.setdefault(edge, []).append(int(tri_facet[t]))
    boundary: list[list[tuple[tuple[int, int], int]]] = [[] for _ in range(num_facets)]
    for edge, facets in across.items():
        if len(facets) == 2 and facets[0] != facets[1]:
            boundary[facets[0]].append((edge, facets[1]))
            boundary[facets[1]].append((edge, facets[0]))
    # Where each facet topples to (itself when stable).
    nxt = np.arange(num_facets)
    for k in range(num_facets):
        n = normals[k]
        ids = np.unique(hull.faces[tri_facet == k])
        centre = verts[ids].mean(axis=0)
        proj = com + n * np.dot(centre - com, n)  # CoM projected on the facet plane
        worst, worst_to = 1e-12 * float(np.max(mesh.extents)), k
        for (a, b), other in boundary[k]:
            m = np.cross(n, verts[b] - verts[a])
            m /= np.linalg.norm(m)
            if np.dot(m, centre - verts[a]) > 0:
                m = -m
            beyond = float(np.dot(m, proj - verts[a]))
            if beyond > worst:
                worst, worst_to = beyond, other
        nxt[k] = worst_to
    final = np.arange(num_facets)
    for k in range(num_facets):
        seen, j = {k}, k
        while nxt[j] != j:
            j = int(nxt[j])
            if j in seen:  # a cycle cannot happen quasi-statically; guard against float ties
                break
            seen.add(j)
        final[k] = j
    weights = np.bincount(
        final[tri_facet], weights=_solid_angles(hull.triangles, com), minlength=num_facets
    )
    stable = np.flatnonzero(weights > 0)
    order = stable[np.argsort(-weights[stable], kind="stable")]
    return normals[order], weights[order] / weights[order].sum()


def _rest_pose(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh in its most probable stable pose, lowest face at z = 0, CoM at x = y = 0, the
    footprint's long axis along x."""
    mesh = mesh.copy()
    normals, _ = stable_poses(mesh)
    down = normals[0]
    rot = trimesh.geometry.align_vectors(down, np.array([0.0, 0.0, -1.0]))
    mesh.apply_transform(rot)
    # The footprint's minimum-area rectangle, long side along x (box-like parts stay axis-aligned).
    transform_2d, rect = trimesh.bounds.oriented_bounds_2D(
        np.asarray(mesh.convex_hull.vertices)[:, :2]
    )
    angle = math.atan2(transform_2d[1, 0], transform_2d[0, 0])
    if rect[1] > rect[0]:
        angle += math.pi / 2
    mesh.apply_transform(trimesh.transformations.rotation_matrix(angle, (0.0, 0.0, 1.0)))
    com = mesh.center_mass
    mesh.apply_translation((-com[0], -com[1], -mesh.bounds[0, 2]))
    return mesh


def _load_mesh_file(spec: PartSpec) -> trimesh.Trimesh:
    path = Path(spec.path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"part.path = {spec.path!r}: file not found")
    if path.suffix.lower() not in (".stl", ".obj"):
        raise ValueError(f"part.path = {spec.path!r}: expected an .stl or .obj file")
    try:
        loaded = trimesh.load(str(path), force="mesh")
    except Exception as e:  # trimesh raises many kinds on bad files
        raise ValueError(f"part.path = {spec.path!r}: cannot read the mesh: {e}") from e
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"part.path = {spec.path!r}: the file holds no triangles (empty mesh)")
    mesh = loaded
    mesh.apply_scale(_UNIT_SCALES[spec.units])
    if not mesh.is_watertight:
        raise ValueError(
            f"part.path = {spec.path!r}: the mesh is not watertight (it has holes or open edges); "
            "a part must be a closed solid"
        )
    extent = float(np.max(mesh.extents))
    lo, hi = PART_SIZE_RANGE_M
    if not lo <= extent <= hi:
        raw = extent / _UNIT_SCALES[spec.units]
        fits = [u for u, k in _UNIT_SCALES.items() if lo <= raw * k <= hi and u != spec.units]
        hint = f" (the file is {raw:.6g} units across: part.units = {fits[0]!r} would fit)"
        raise ConfigError(
            f"part.units = {spec.units!r}: the part {spec.path!r} is {extent:.6g} m across, "
            f"outside the allowed {lo:g} m .. {hi:g} m{hint if fits else ''}; check part.units"
        )
    bodies = [b for b in mesh.split(only_watertight=False) if b.volume > 0]
    if len(bodies) > 1 and not spec.allow_multiple_bodies:
        sizes = ", ".join(f"{b.volume * 1e9:.4g}" for b in bodies[:8])
        raise ConfigError(
            f"part.path = {spec.path!r}: the mesh holds {len(bodies)} disjoint solids (volumes "
            f"{sizes}{', ...' if len(bodies) > 8 else ''} mm^3), which would be simulated as one "
            "rigid part; export one solid, or set part.allow_multiple_bodies = true to take them "
            "as one rigid body"
        )
    volume = float(mesh.volume)
    if volume <= 0:
        raise ValueError(
            f"part.path = {spec.path!r}: degenerate mesh, volume = {volume:.3g} m^3 (zero, or "
            "negative: the faces are inside out); the part must be a solid of positive volume"
        )
    obb = np.sort(np.asarray(mesh.bounding_box_oriented.primitive.extents))
    if obb[0] < 1e-3 * obb[-1]:
        raise ValueError(
            f"part.path = {spec.path!r}: degenerate (flat) mesh, {obb[0]:.3g} m thin against "
            f"{obb[-1]:.3g} m across"
        )
    return mesh


# Rotational symmetry detection (`detect_symmetry`): a turn is a symmetry when the part and its
# turned copy differ by at most this fraction of the part's volume. A 64-sided prism (a CAD
# cylinder) turned by any angle differs by < 0.07 %, a hexagonal prism turned by 1 rad by 1.3 %,
# the default lever turned by 180 deg by 7.6 %.
SYMMETRY_VOLUME_TOL = 0.005
# turns (rad) that no n-fold symmetry of order <= SYMMETRY_MAX_ORDER maps onto itself: a part
# that survives all of them is axial
_AXIAL_TEST_TURNS = (1.0, 2.399963229728653, 0.4084070449666731)  # 1 rad, golden angle, 23.4 deg
SYMMETRY_MAX_ORDER = 24


def _manifold(mesh: trimesh.Trimesh):
    import manifold3d  # optional dependency

    return manifold3d.Manifold(
        mesh=manifold3d.Mesh(
            vert_properties=np.asarray(mesh.vertices, np.float32),
            tri_verts=np.asarray(mesh.faces, np.uint32),
        )
    )


def rotation_mismatch(mesh: trimesh.Trimesh, angle_rad: float) -> float:
    """1 - V(part ∩ part turned by `angle_rad` about the z axis) / V(part): 0 when the turn maps
    the part onto itself (manifold3d booleans; the mesh in its part frame, z through the CoM)."""
    part = _manifold(mesh)
    turned = part.rotate((0.0, 0.0, math.degrees(angle_rad)))
    return float(1.0 - (part ^ turned).volume() / part.volume())


def detect_symmetry(
    mesh: trimesh.Trimesh,
    *,
    tol: float = SYMMETRY_VOLUME_TOL,
    max_order: int = SYMMETRY_MAX_ORDER,
) -> tuple[str, int]:
    """The part's rotational symmetry about the vertical through its centre of mass, as
    `part.symmetry` and `part.symmetry_order` would state it.

    A turn is a symmetry when `rotation_mismatch` is at most `tol`. "axial" when three turns
    unrelated to any small order (1 rad, the golden angle, 23.4 deg) all are; else "n-fold" with
    the largest N <= `max_order` whose turn 2 pi / N is; else "none".

    Args:
      mesh: the part in its part frame (`load_part(...).mesh`: resting pose, CoM at x = y = 0).

    Returns:
      ("axial", 1), ("n-fold", N) or ("none", 1).
    """
    if all(rotation_mismatch(mesh, t) <= tol for t in _AXIAL_TEST_TURNS):
        return "axial", 1
    for order in range(max_order, 1, -1):
        if rotation_mismatch(mesh, 2.0 * math.pi / order) <= tol:
            return "n-fold", order
    return "none", 1


def _volume_deviation(hulls: tuple[trimesh.Trimesh, ...], mesh: trimesh.Trimesh) -> float:
    union = _union(list(hulls))
    return float(union.volume / mesh.volume - 1.0)


def load_part(
    spec: PartSpec,
    *,
    max_volume_deviation: float = MAX_HULL_VOLUME_DEVIATION,
    coacd_options: dict[str, Any] | None = None,
) -> Part:
    """Load the part of `spec`, in its resting pose, with its convex decomposition.

    `kind="default"`: the built-in lever (`default_part_mesh`), one hull. `kind="mesh"`: the STL or
    OBJ at `spec.path`, scaled by `spec.units`, put in its most probable stable pose
    (trimesh.poses.compute_stable_poses), decomposed into <= `spec.max_hulls` convex pieces with
    CoACD (a convex mesh stays one hull), each thinned to <= `spec.max_hull_vertices` vertices by
    farthest-point sampling of its vertices.

    Args:
      spec: the part spec.
      max_volume_deviation: largest allowed |V(union of hulls) / V(mesh) - 1|.
      coacd_options: overrides of `COACD_DEFAULTS` (e.g. a lower resolution for tests).

    Returns:
      The Part; `volume_deviation` reports the decomposition's volume deviation.

    Raises:
      FileNotFoundError: part.path does not exist.
      ConfigError: a size outside PART_SIZE_RANGE_M for part.units (named, with the units that
        would fit), or several disjoint solids without part.allow_multiple_bodies.
      ValueError: unreadable or empty file, non-watertight or degenerate mesh; or the
        decomposition needs more than part.max_hulls hulls (or part.max_hull_vertices
        vertices) to stay within max_volume_deviation.
    """
    if spec.kind == "default":
        mesh = default_part_mesh()
        com = mesh.center_mass
        mesh.apply_translation((-com[0], -com[1], -mesh.bounds[0, 2]))
        hull = _reduce_hull(mesh.vertices, spec.max_hull_vertices)
        return Part(mesh, (hull,), "default_lever", _volume_deviation((hull,), mesh))

    mesh = _rest_pose(_load_mesh_file(spec))
    name = Path(spec.path).stem
    if mesh.is_convex:
        hull = _reduce_hull(mesh.vertices, spec.max_hull_vertices)
        return Part(mesh, (hull,), name, _volume_deviation((hull,), mesh))

    import coacd  # optional dependency

    options = {**COACD_DEFAULTS, **(coacd_options or {})}
    coacd.set_log_level("error")
    pieces = coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)),
        max_convex_hull=spec.max_hulls,
        **options,
    )
    full = tuple(trimesh.convex.convex_hull(np.asarray(v)) for v, _ in pieces)
    hulls = tuple(_reduce_hull(h.vertices, spec.max_hull_vertices) for h in full)
    deviation = _volume_deviation(hulls, mesh)
    log.info("part %s: %d convex hulls, volume deviation %.2f%%", name, len(hulls), 100 * deviation)
    if abs(deviation) > max_volume_deviation:
        full_dev = _volume_deviation(full, mesh)
        if abs(full_dev) > max_volume_deviation:
            raise ValueError(
                f"part.max_hulls = {spec.max_hulls} is too few for {spec.path!r}: its "
                f"{len(full)} convex hulls deviate {100 * full_dev:.1f}% in volume from the mesh "
                f"(allowed {100 * max_volume_deviation:.0f}%); raise part.max_hulls (max 64)"
            )
        raise ValueError(
            f"part.max_hull_vertices = {spec.max_hull_vertices} is too few for {spec.path!r}: the "
            f"thinned hulls deviate {100 * deviation:.1f}% in volume from the mesh (allowed "
            f"{100 * max_volume_deviation:.0f}%); raise part.max_hull_vertices (max 256)"
        )
    return Part(mesh, hulls, name, deviation)
