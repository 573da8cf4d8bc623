"""Tests of mjxgrip.geometry: finger boxes vs exact CSG, indices, sanity checks, part loading."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from mjxgrip import geometry as G
from mjxgrip.config import ConfigError, FingerSpec, PartSpec

CUTS = G.CUT_FAMILIES
CHEAP_COACD = {"resolution": 400, "mcts_iterations": 20, "mcts_nodes": 10, "mcts_max_depth": 2}


# A fixed reference design (the numbers below are computed from it, not from FingerSpec defaults).
REFERENCE = {
    "length_mm": 40.0,
    "width_mm": 12.0,
    "depth_mm": 20.0,
    "chfdepth": 0.2,
    "chfangle_deg": 45.0,
    "cutdepth_mm": 4.5,
    "cutangle_deg": 90.0,
    "cutfill": 0.0,
    "cutwidth_mm": 2.0,
    "wallangle1_deg": 45.0,
    "wallangle2_deg": 45.0,
    "tcpoffset_mm": 4.0,
    "jawdist_mm": 0.0,
    "stroke_mm": 60.0,
    "force_n": 40.0,
}


def _spec(cut: str, **kw) -> FingerSpec:
    base = {"cutfill": 0.4} if cut == "flat_v" else {}
    if cut == "trapezoid":  # asymmetric walls exercise both wall boxes differently
        base = {"wallangle1_deg": 20.0, "wallangle2_deg": 35.0, "cutwidth_mm": 3.0}
    return FingerSpec(cut=cut, **{**REFERENCE, **base, **kw})


def _params(cut: str, **kw) -> G.FingerParams:
    return G.FingerParams.from_spec(_spec(cut, **kw))


def _random_sane(cut: str, seed: int) -> G.FingerParams:
    """A random sane design with a real groove (d > 0.5 mm, except flat) and a real chamfer."""
    rng = np.random.default_rng(seed)
    for _ in range(10_000):
        values = {f: rng.uniform(*G.PARAM_BOUNDS[f]) for f in G.FINGER_FIELDS}
        values["chfdepth"] = rng.uniform(0.05, 0.5)
        values["cutdepth"] = rng.uniform(0.5e-3, 10e-3)
        values["cutfill"] = rng.uniform(0.1, 0.8)
        p = G.FingerParams(**{k: np.float32(v) for k, v in values.items()})
        try:
            G.check_finger_params(p, cut)
        except ValueError:
            continue
        return p
    raise AssertionError("no sane design found")  # pragma: no cover


DESIGNS = [("default", None), ("reference", None), ("random", 1), ("random", 2), ("random", 3)]


def _design(cut: str, which) -> G.FingerParams:
    kind, seed = which
    if kind == "default":  # FingerSpec's own defaults for this cut
        return G.FingerParams.from_spec(FingerSpec(cut=cut))
    return _params(cut) if kind == "reference" else _random_sane(cut, seed)


def _winding(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Generalized winding number of a closed mesh at points (N, 3): 1 inside, 0 outside."""
    tri = np.asarray(mesh.triangles)[None] - points[:, None, None, :]  # (N, M, 3, 3)
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    num = np.einsum("nmi,nmi->nm", a, np.cross(b, c))
    den = (
        la * lb * lc
        + np.einsum("nmi,nmi->nm", a, b) * lc
        + np.einsum("nmi,nmi->nm", a, c) * lb
        + np.einsum("nmi,nmi->nm", b, c) * la
    )
    return (2.0 * np.arctan2(num, den)).sum(axis=1) / (4.0 * np.pi)


def _surface_distance(mesh: trimesh.Trimesh, point) -> float:
    tris = np.asarray(mesh.triangles)
    closest = trimesh.triangles.closest_point(tris, np.repeat(np.asarray([point]), len(tris), 0))
    return float(np.min(np.linalg.norm(closest - np.asarray(point), axis=1)))


def _box_points(boxes: G.FingerBoxes, i: int, rng, num: int = 150) -> np.ndarray:
    """Box i's 8 corners (pulled 1e-4 of the half-size inwards) and `num` random interior points."""
    half = np.asarray(boxes.half_size[i], np.float64)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    local = np.concatenate([signs * (1 - 1e-4), rng.uniform(-1, 1, (num, 3))]) * half
    rot = trimesh.transformations.quaternion_matrix(np.asarray(boxes.quat[i], np.float64))[:3, :3]
    return local @ rot.T + np.asarray(boxes.pos[i], np.float64)


def _tucked(boxes: G.FingerBoxes) -> np.ndarray:
    return np.all(np.isclose(np.asarray(boxes.half_size), G.TUCK_HALF_SIZE_M), axis=-1)


# ---------------------------------------------------------------------------------------------
# Boxes against the exact CSG mesh


@pytest.mark.parametrize("which", DESIGNS, ids=lambda w: f"{w[0]}{w[1] or ''}")
@pytest.mark.parametrize("cut", CUTS)
def test_union_matches_csg_volume_and_boxes_stay_inside(cut, which):
    p = _design(cut, which)
    exact = G.finger_mesh(p, cut)
    union = G.primitive_union_mesh(p, cut)
    assert exact.is_watertight and union.is_watertight
    v_formula = float(G.finger_volume(p, cut))
    # The issue asks for 1%; the decomposition is exact, so float32 rounding (measured <= 1.2e-7)
    # is all that is left.
    assert union.volume == pytest.approx(exact.volume, rel=1e-6)
    assert exact.volume == pytest.approx(v_formula, rel=1e-6)
    # No box pokes out of the finger: with the equal volumes above, union == finger.
    boxes = G.finger_boxes(p, cut)
    rng = np.random.default_rng(0)
    real = ~_tucked(boxes)
    assert real[0], "the back box always exists"
    pts = np.concatenate([_box_points(boxes, i, rng) for i in range(G.NUM_FINGER_BOXES)])
    wind = _winding(exact, pts)
    assert np.all(wind > 0.5), f"{np.sum(wind <= 0.5)} box points outside the finger"
    # Designs with a groove and a chamfer use every rotated box.
    if which[0] == "random" and cut != "flat":
        assert real.all(), dict(zip(G.FINGER_BOX_NAMES, real, strict=True))


def _in_any_box(boxes: G.FingerBoxes, pts: np.ndarray) -> np.ndarray:
    inside = np.zeros(len(pts), bool)
    for i in range(G.NUM_FINGER_BOXES):
        q = np.asarray(boxes.quat[i], np.float64)
        rot = trimesh.transformations.quaternion_matrix(q)[:3, :3]
        local = (pts - np.asarray(boxes.pos[i], np.float64)) @ rot
        inside |= np.all(np.abs(local) <= np.asarray(boxes.half_size[i], np.float64) + 1e-9, 1)
    return inside


def _material_triangle_points(p: G.FingerParams, cut: str, rng) -> np.ndarray:
    """Points in the three triangles the rotated boxes must fill: both wall triangles (between the
    wall, z = -d and the mouth) and the chamfer triangle, with each triangle's vertices pulled 0.1%
    towards its centroid (the corners a too-thin box leaves empty) and random interior points."""
    g = jax.tree.map(float, G.groove_trapezoid(p, cut))
    length, width, depth = float(p.length), float(p.width), float(p.depth)
    c = float(p.chfdepth) * width
    x_c = length - c / math.tan(float(p.chfangle))

    def fill(tri2d):
        tri2d = np.asarray(tri2d)
        centre = tri2d.mean(0)
        corners = centre + (1 - 1e-3) * (tri2d - centre)
        bary = rng.dirichlet(np.ones(3), 400)
        return np.concatenate([corners, (1 - 1e-4) * (bary @ tri2d) + 1e-4 * centre])

    out = []
    m1 = g.b1 + g.d * math.tan(g.beta1)
    m2 = g.b2 + g.d * math.tan(g.beta2)
    for tri in ([(-g.b1, -g.d), (-m1, 0.0), (-m1, -g.d)], [(g.b2, -g.d), (m2, 0.0), (m2, -g.d)]):
        yz = fill(tri)
        out.append(np.column_stack([rng.uniform(0, length, len(yz)), yz]))
    xz = fill([(x_c, -width), (length, -width + c), (x_c, -width + c)])
    out.append(np.column_stack([xz[:, 0], rng.uniform(-depth / 2, depth / 2, len(xz)), xz[:, 1]]))
    return np.concatenate(out)


@pytest.mark.parametrize("which", DESIGNS[1:], ids=lambda w: f"{w[0]}{w[1] or ''}")
@pytest.mark.parametrize("cut", ["v", "flat_v", "trapezoid"])
def test_boxes_fill_the_wall_and_chamfer_triangles(cut, which):
    p = _design(cut, which)
    pts = _material_triangle_points(p, cut, np.random.default_rng(1))
    covered = _in_any_box(G.finger_boxes(p, cut), pts)
    assert covered.all(), f"{np.sum(~covered)} of {len(pts)} material points in no box"


def test_flat_finger_union_is_plain_box_minus_chamfer():
    p = _params("flat", chfdepth=0.0)
    boxes = G.finger_boxes(p, "flat")
    assert _tucked(boxes).tolist() == [False, True, True, True, True, True, True]
    union = G.primitive_union_mesh(p, "flat")
    length, width, depth = 0.040, 0.012, 0.020
    assert union.volume == pytest.approx(length * width * depth, rel=1e-5)
    np.testing.assert_allclose(
        union.bounds, [[0, -depth / 2, -width], [length, depth / 2, 0]], atol=1e-8
    )
    # With the chamfer: the box minus the chamfer triangle, and the tip box is real.
    p = _params("flat", chfdepth=0.25, chfangle_deg=30.0)
    c = 0.25 * width
    union = G.primitive_union_mesh(p, "flat")
    expected = length * width * depth - depth * c**2 / (2 * math.tan(math.radians(30.0)))
    assert union.volume == pytest.approx(expected, rel=1e-5)
    assert _tucked(G.finger_boxes(p, "flat")).tolist()[:3] == [False, False, False]


def test_v_groove_wall_points_lie_on_the_union_surface():
    cut = "v"
    p = _params(cut)
    d, beta, length = 0.0045, math.radians(45.0), 0.040
    union = G.primitive_union_mesh(p, cut)
    for sign in (-1.0, 1.0):
        on_wall = (length / 2, sign * (d / 2) * math.tan(beta), -d / 2)
        assert _surface_distance(union, on_wall) < 1e-6
        # 0.1 mm into the groove is empty, 0.1 mm into the wall is material.
        into_groove = (on_wall[0], on_wall[1] - sign * 1e-4, on_wall[2])
        into_wall = (on_wall[0], on_wall[1] + sign * 1e-4, on_wall[2])
        assert _winding(union, np.array([into_groove, into_wall])).round(6).tolist() == [0, 1]
    # The groove apex at mid-length is on the surface too.
    assert _surface_distance(union, (length / 2, 0.0, -d)) < 1e-6


def test_wall_box_face_lies_on_the_groove_wall():
    """The wall box's face holds the wall: its 4 face corners are on the wall line segment."""
    cut = "trapezoid"
    p = _params(cut)
    g = G.groove_trapezoid(p, cut)
    boxes = G.finger_boxes(p, cut)
    for i, sign, b, beta in ((3, -1, g.b1, g.beta1), (4, 1, g.b2, g.beta2)):
        corners = _box_points(boxes, i, np.random.default_rng(0), num=0)
        d = float(g.d)
        # Signed distance from the wall line, positive into the material.
        n = np.array([sign * math.cos(float(beta)), -math.sin(float(beta))])
        foot = np.array([sign * float(b), -d])
        dist = (corners[:, 1:] - foot) @ n
        on_wall = np.abs(dist) < 1e-6
        assert on_wall.sum() == 4 and np.all(dist > -1e-6)


def test_overhang_constraints_are_needed():
    """Just past each extra sanity limit a rotated box would poke out; just inside it does not."""
    depth = 0.020

    def max_abs_y(p, cut):
        b = G.finger_boxes(p, cut)
        pts = [_box_points(b, i, np.random.default_rng(0), num=0) for i in range(7)]
        return np.max(np.abs(np.concatenate(pts)[:, 1]))

    # V mouth + wall overhang: m + d sin(b) cos(b) <= depth / 2, with b = 60 deg.
    beta = math.radians(60.0)
    d_limit = (depth / 2) / (math.tan(beta) + math.sin(beta) * math.cos(beta))
    for scale, sane in ((0.99, True), (1.01, False)):
        p = _params("v", cutangle_deg=120.0, cutdepth_mm=1e3 * d_limit * scale, width_mm=20.0)
        assert bool(G.finger_sanity(p, "v")) is sane
        assert bool(max_abs_y(p, "v") <= depth / 2 + 1e-9) is sane


# ---------------------------------------------------------------------------------------------
# JAX contract


@pytest.fixture(scope="module")
def batch4():
    designs = [_params("trapezoid")] + [_random_sane("trapezoid", s) for s in (11, 12, 13)]
    return designs, jax.tree.map(lambda *x: jnp.stack(x), *designs)


def test_finger_boxes_jit_vmap_matches_per_design(batch4):
    designs, batch = batch4
    fn = jax.jit(jax.vmap(functools.partial(G.finger_boxes, cut="trapezoid")))
    out = fn(batch)
    assert out.half_size.shape == (4, 7, 3) and out.quat.shape == (4, 7, 4)
    assert out.rbound.shape == (4, 7) and out.pos.dtype == jnp.float32
    direct = G.finger_boxes(batch, "trapezoid")  # plain batch shape, no vmap
    for i, p in enumerate(designs):
        one = G.finger_boxes(p, "trapezoid")
        for a, b, c in zip(out, one, direct, strict=True):
            np.testing.assert_allclose(a[i], b, atol=1e-8)
            np.testing.assert_allclose(c[i], b, atol=1e-8)
    # The designs differ, so the batch is not one design repeated.
    assert np.ptp(np.asarray(out.half_size), axis=0).max() > 1e-3
    np.testing.assert_allclose(out.rbound, np.linalg.norm(out.half_size, axis=-1), rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(out.quat, axis=-1), 1.0, atol=1e-6)
    sane = jax.jit(functools.partial(G.finger_sanity, cut="trapezoid"))(batch)
    assert sane.shape == (4,) and bool(sane.all())
    vols = jax.jit(jax.vmap(functools.partial(G.finger_volume, cut="trapezoid")))(batch)
    for i, p in enumerate(designs):
        assert float(vols[i]) == pytest.approx(float(G.finger_volume(p, "trapezoid")), rel=1e-6)


# ---------------------------------------------------------------------------------------------
# Indices


def test_stress_index_closed_form_and_trends():
    # No chamfer: sigma_max = 6 x_tcp F / (depth (width - d)^2) at the base.
    p = _params("v", chfdepth=0.0)
    x_tcp, h = 0.040 - 0.004, 0.012 - 0.0045
    sigma = 6 * x_tcp * 40.0 / (0.020 * h**2)
    assert float(G.stress_index(p, "v")) == pytest.approx(1 - sigma / 25e6, rel=1e-5)
    # A short, thick finger with a steep chamfer under the TCP: the peak is on the chamfer, and
    # the analytic max equals a dense search over x.
    p = _params(
        "flat", width_mm=30.0, chfdepth=0.89, chfangle_deg=70.0, length_mm=18.5, tcpoffset_mm=0.1
    )
    c, tan_phi = 0.89 * 0.030, math.tan(math.radians(70.0))
    x_c, x_tcp = 0.0185 - c / tan_phi, 0.0184
    x = np.linspace(0.0, x_tcp, 200_001)
    sigma = 6 * (x_tcp - x) * 40.0 / (0.020 * (0.030 - np.clip((x - x_c) * tan_phi, 0, c)) ** 2)
    assert sigma.max() > 1.2 * sigma[0] and x[np.argmax(sigma)] > x_c  # the peak is on the chamfer
    assert float(G.stress_index(p, "flat")) == pytest.approx(1 - sigma.max() / 25e6, abs=1e-6)
    # Trends.
    s = [float(G.stress_index(_params("v", force_n=f), "v")) for f in (10.0, 40.0, 160.0)]
    assert s[0] > s[1] > s[2]
    s = [float(G.stress_index(_params("v", width_mm=w), "v")) for w in (16.0, 12.0, 9.0)]
    assert s[0] > s[1] > s[2]
    assert float(G.stress_index(_params("v")._replace(force=0.0), "v")) == 1.0  # a 0 N design


def test_volume_index_falls_with_depth():
    v = [float(G.volume_index(_params("v", depth_mm=dep), "v", 2e-5)) for dep in (10.0, 20.0, 30.0)]
    assert v[0] > v[1] > v[2]
    p = _params("v")
    assert v[1] == pytest.approx(1 - float(G.finger_volume(p, "v")) / 2e-5, rel=1e-6)


# ---------------------------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize(
    "cut, change, field",
    [
        ("v", {"length": np.nan}, "length"),
        ("v", {"force": np.inf}, "force"),
        ("v", {"width": 0.5}, "width"),
        ("v", {"depth": 0.0}, "depth"),
        ("flat", {"tcpoffset": 0.040}, "tcpoffset"),
        ("v", {"cutdepth": 0.0099}, "cutdepth"),  # width 12 mm - chamfer 2.4 mm = 9.6 mm left
        ("trapezoid", {"cutdepth": 0.008}, "cutdepth"),  # wall box reaches below the chamfer
        ("v", {"cutangle": math.radians(150.0), "depth": 0.010}, "cutangle"),  # mouth too wide
        ("trapezoid", {"cutwidth": 0.019}, "cutwidth"),
        ("flat", {"length": 0.02, "chfdepth": 0.4, "chfangle": math.radians(10.0)}, "chfdepth"),
        ("flat", {"chfdepth": 0.7, "chfangle": math.radians(30.0)}, "chfdepth"),  # box too high
        ("flat_v", {"chfdepth": 0.55}, "chfdepth"),  # chamfer box above the groove bottom
    ],
)
def test_insane_designs_raise_naming_the_field(cut, change, field):
    p = _params(cut)._replace(**{k: jnp.float32(v) for k, v in change.items()})
    with pytest.raises(ValueError, match=rf"FingerParams\.{field} ") as err:
        G.check_finger_params(p, cut)
    assert "allowed" in str(err.value)
    assert not bool(G.finger_sanity(p, cut))
    G.check_finger_params(_params(cut), cut)  # the unchanged design passes
    assert bool(G.finger_sanity(_params(cut), cut))


def test_check_reports_batch_index_and_sanity_is_elementwise(batch4):
    _, batch = batch4
    bad = batch._replace(tcpoffset=batch.tcpoffset.at[2].set(batch.length[2] + 1e-3))
    with pytest.raises(ValueError, match=r"tcpoffset .* at batch index \(2,\)"):
        G.check_finger_params(bad, "trapezoid")
    assert G.finger_sanity(bad, "trapezoid").tolist() == [True, True, False, True]
    with pytest.raises(ValueError, match="finger.cut"):
        G.check_finger_params(batch, "round")


def test_spec_round_trip():
    spec = _spec("trapezoid")
    p = G.FingerParams.from_spec(spec)
    assert p.length.dtype == jnp.float32 and p.length.shape == ()
    assert float(p.chfangle) == pytest.approx(math.radians(spec.chfangle_deg))
    back = p.to_spec_dict(cut="trapezoid")
    spec_dict = dataclasses.asdict(spec)
    assert set(back) <= set(spec_dict)
    assert len(back) == len(G.FINGER_FIELDS) + 1  # every parameter, plus "cut"
    for key, value in back.items():
        assert spec_dict[key] == value, key  # exact: float32 noise is rounded away
    batch = jax.tree.map(lambda x: jnp.stack([x, 2 * x]), p)
    assert batch.to_spec_dict()["length_mm"] == [40.0, 80.0]


def test_export_stl_round_trip(tmp_path):
    p = _params("v")
    path = G.export_finger_stl(p, "v", tmp_path / "finger.stl", units="mm")
    loaded = trimesh.load(path)
    assert loaded.is_watertight
    assert loaded.volume == pytest.approx(float(G.finger_volume(p, "v")) * 1e9, rel=1e-5)


# ---------------------------------------------------------------------------------------------
# Parts


def _l_bracket_mm() -> trimesh.Trimesh:
    a = trimesh.creation.box((30.0, 10.0, 5.0))
    a.apply_translation((15.0, 5.0, 2.5))
    b = trimesh.creation.box((8.0, 10.0, 20.0))
    b.apply_translation((4.0, 5.0, 10.0))
    return trimesh.boolean.union([a, b], engine="manifold")


def test_default_part_single_small_hull_resting_on_its_face():
    part = G.load_part(PartSpec())
    assert len(part.hulls) == 1 and len(part.hulls[0].vertices) <= 64
    assert part.mesh.is_watertight and part.hulls[0].is_convex
    assert part.mesh.bounds[0, 2] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(part.mesh.center_mass[:2], 0.0, atol=1e-9)
    assert part.hulls[0].volume == pytest.approx(part.mesh.volume, rel=1e-9)
    normals, probs = G.stable_poses(part.mesh)
    assert probs.sum() == pytest.approx(1.0)
    assert abs(normals[0][2]) == pytest.approx(1.0)  # resting on a flat face (either side)


def test_stable_poses_of_a_brick_prefer_its_largest_face():
    normals, probs = G.stable_poses(trimesh.creation.box((0.01, 0.02, 0.03)))
    assert len(probs) == 6 and np.all(np.diff(probs) <= 1e-12)
    assert abs(normals[0][0]) == pytest.approx(1.0)  # the 20 x 30 face
    assert abs(normals[-1][2]) == pytest.approx(1.0)  # the 10 x 20 face


def test_load_nonconvex_stl_decomposes(tmp_path):
    path = tmp_path / "bracket.stl"
    mesh_mm = _l_bracket_mm()
    mesh_mm.export(path)
    spec = PartSpec(kind="mesh", path=str(path), units="mm", max_hulls=8, max_hull_vertices=16)
    part = G.load_part(spec, coacd_options=CHEAP_COACD)
    assert part.name == "bracket"
    assert part.mesh.volume == pytest.approx(mesh_mm.volume * 1e-9, rel=1e-9)
    assert len(part.hulls) >= 2
    assert all(len(h.vertices) <= 16 and h.is_convex for h in part.hulls)
    union = trimesh.boolean.union(list(part.hulls), engine="manifold")
    assert union.volume == pytest.approx(part.mesh.volume, rel=0.05)
    assert part.volume_deviation == pytest.approx(union.volume / part.mesh.volume - 1, abs=1e-9)
    # Resting pose: on its L-shaped side (the most probable face), long axis along x.
    assert part.mesh.bounds[0, 2] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(part.mesh.center_mass[:2], 0.0, atol=1e-9)
    np.testing.assert_allclose(np.sort(part.mesh.extents), [0.010, 0.020, 0.030], atol=1e-9)
    assert part.mesh.extents[2] == pytest.approx(0.010)
    assert part.mesh.extents[0] == pytest.approx(0.030)
    # The hulls are in the same frame: their union spans the mesh.
    np.testing.assert_allclose(union.bounds, part.mesh.bounds, atol=5e-4)
    # One hull cannot hold an L: the error names part.max_hulls.
    with pytest.raises(ValueError, match="part.max_hulls"):
        G.load_part(dataclasses.replace(spec, max_hulls=1), coacd_options=CHEAP_COACD)


def test_convex_mesh_gives_one_hull_and_units_scale(tmp_path):
    path = tmp_path / "brick.obj"
    trimesh.creation.box((1.0, 0.5, 0.25)).export(path)
    for units, scale in (("in", 0.0254), ("mm", 1e-3)):
        part = G.load_part(PartSpec(kind="mesh", path=str(path), units=units))
        assert len(part.hulls) == 1
        np.testing.assert_allclose(np.sort(part.mesh.extents), np.array([0.25, 0.5, 1.0]) * scale)
        assert part.mesh.extents[2] == pytest.approx(0.25 * scale)  # on its largest face
    tiny = _write(tmp_path / "tiny.stl", trimesh.creation.box((0.5, 0.5, 0.5)))
    with pytest.raises(ValueError, match=r"part.units = 'mm'"):  # 0.5 mm across: too small
        G.load_part(PartSpec(kind="mesh", path=str(tiny), units="mm"))
    big = _write(tmp_path / "big.stl", _l_bracket_mm())
    with pytest.raises(ValueError, match=r"part.units = 'm'"):  # a 30 m bracket: too big
        G.load_part(PartSpec(kind="mesh", path=str(big), units="m"))


def _write(path, mesh):
    mesh.export(path)
    return path


def test_bad_part_files_raise_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="part.path"):
        G.load_part(PartSpec(kind="mesh", path=str(tmp_path / "nope.stl")))
    empty = tmp_path / "empty.stl"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match=r"part.path .*(empty|cannot read)"):
        G.load_part(PartSpec(kind="mesh", path=str(empty)))
    open_box = trimesh.creation.box((10.0, 10.0, 10.0))
    open_box.update_faces(np.arange(len(open_box.faces)) != 0)
    with pytest.raises(ValueError, match="not watertight"):
        G.load_part(PartSpec(kind="mesh", path=str(_write(tmp_path / "open.stl", open_box))))
    inverted = trimesh.creation.box((10.0, 10.0, 10.0))
    inverted.invert()
    with pytest.raises(ValueError, match="volume"):
        G.load_part(PartSpec(kind="mesh", path=str(_write(tmp_path / "inv.stl", inverted))))
    sheet = trimesh.creation.box((40.0, 40.0, 0.01))
    with pytest.raises(ValueError, match="flat"):
        G.load_part(PartSpec(kind="mesh", path=str(_write(tmp_path / "sheet.stl", sheet))))


def test_disjoint_solids_refused_unless_taken_as_one_body(tmp_path):
    """Two 10 x 10 x 10 mm boxes 5 mm apart in one STL: refused by default (the error names
    part.path and the key); with part.allow_multiple_bodies they load as one rigid part of
    both volumes."""
    a = trimesh.creation.box((10.0, 10.0, 10.0))
    b = trimesh.creation.box((10.0, 10.0, 10.0))
    b.apply_translation((15.0, 0.0, 0.0))
    path = _write(tmp_path / "two.stl", trimesh.util.concatenate([a, b]))
    spec = PartSpec(kind="mesh", path=str(path), max_hulls=4)
    with pytest.raises(ConfigError, match=r"part.path = .*two.stl.* 2 disjoint solids") as e:
        G.load_part(spec, coacd_options=CHEAP_COACD)
    assert "part.allow_multiple_bodies = true" in str(e.value)
    part = G.load_part(
        dataclasses.replace(spec, allow_multiple_bodies=True), coacd_options=CHEAP_COACD
    )
    assert part.mesh.volume == pytest.approx(2e-6, rel=1e-9)
    assert len(part.hulls) >= 2
    # one solid with a closed cavity is one body (its inner shell has negative volume)
    hollow = trimesh.creation.box((20.0, 20.0, 20.0))
    cavity = trimesh.creation.box((8.0, 8.0, 8.0))
    cavity.invert()
    shell = _write(tmp_path / "hollow.stl", trimesh.util.concatenate([hollow, cavity]))
    loaded = G.load_part(PartSpec(kind="mesh", path=str(shell)), coacd_options=CHEAP_COACD)
    assert loaded.mesh.volume == pytest.approx((20**3 - 8**3) * 1e-9, rel=1e-6)


def test_part_size_out_of_range_names_the_units_that_fit(tmp_path):
    path = _write(tmp_path / "pin.stl", trimesh.creation.cylinder(radius=6.0, height=8.0))
    with pytest.raises(
        ConfigError,
        match=r"part.units = 'm': .* 12 m across, outside the allowed 0.001 m .. 1 m .*"
        r"part.units = 'mm' would fit",
    ):
        G.load_part(PartSpec(kind="mesh", path=str(path), units="m"))


def _prism(sections: int) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=0.006, height=0.008, sections=sections)
    m.apply_translation((0.0, 0.0, 0.004))
    return m


def test_detect_symmetry_of_round_polygonal_and_lever_parts(tmp_path):
    path = _write(tmp_path / "pin.stl", trimesh.creation.cylinder(radius=6.0, height=8.0))
    pin = G.load_part(PartSpec(kind="mesh", path=str(path)))  # 12 mm x 8 mm, on its end
    assert G.detect_symmetry(pin.mesh) == ("axial", 1)
    assert G.detect_symmetry(_prism(6)) == ("n-fold", 6)
    assert G.detect_symmetry(_prism(5)) == ("n-fold", 5)
    assert G.detect_symmetry(trimesh.creation.box((0.02, 0.01, 0.005))) == ("n-fold", 2)
    assert G.detect_symmetry(trimesh.creation.box((0.01, 0.01, 0.005))) == ("n-fold", 4)
    lever = G.load_part(PartSpec()).mesh
    assert G.detect_symmetry(lever) == ("none", 1)
    # the lever's two bosses differ (radii 5 and 4 mm): half a turn leaves 7.6 % unmatched
    assert G.rotation_mismatch(lever, math.pi) == pytest.approx(0.0755, abs=0.002)
    assert G.rotation_mismatch(_prism(6), math.pi / 3) < 1e-5


def test_default_lever_is_37_by_10_by_8_mm():
    np.testing.assert_allclose(G.default_part_mesh().extents, [0.037, 0.010, 0.008], atol=1e-9)
