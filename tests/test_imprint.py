"""Tests of mjxgrip.imprint: imprint finger meshes, their convex decomposition and bad input.

Oracles are independent of the boolean engine: the default lever is a prism, so the part inside the
blank is its outline clipped to the blank's footprint (Sutherland-Hodgman, below) times the height
inside the blank; pocket occupancy is estimated by Monte Carlo with half-space tests.
"""

from __future__ import annotations

import dataclasses
import io
import math

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

from mjxgrip import imprint as im
from mjxgrip.geometry import LEVER_BOSS_RADII_M, default_part_mesh

BLANK = dict(length=0.04, width=0.012, depth=0.02, tip_clearance=0.001)
NOMINAL = im.ImprintSpec(press_depth_m=0.003, clearance_m=0.0)
SWEPT = im.ImprintSpec(
    press_depth_m=0.003,
    clearance_m=0.0002,
    sweep_theta_rad=math.radians(10.0),
    sweep_z_m=0.002,
)


@pytest.fixture(scope="module")
def part():
    return default_part_mesh()


@pytest.fixture(scope="module")
def nominal_pair(part):
    return im.imprint_fingers(part, spec=NOMINAL, **BLANK)


@pytest.fixture(scope="module")
def swept_pair(part):
    return im.imprint_fingers(part, spec=SWEPT, **BLANK)


# ---------------------------------------------------------------------------------------------
# Helpers (oracles)


def _outline(part) -> np.ndarray:
    pts = np.asarray(part.vertices[:, :2])
    return pts[ConvexHull(pts).vertices]  # counter-clockwise


def _clip(poly: np.ndarray, normal, offset) -> np.ndarray:
    """Sutherland-Hodgman: keep the part of `poly` with normal . p <= offset."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        da, db = np.dot(normal, a) - offset, np.dot(normal, b) - offset
        if da <= 0:
            out.append(a)
        if da * db < 0:
            out.append(a + (b - a) * (da / (da - db)))
    return np.asarray(out)


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _clipped_outline(part, side: str, spec: im.ImprintSpec) -> np.ndarray:
    """The part's outline inside the footprint of that side's blank (part frame)."""
    lo, hi = part.bounds
    poly = _outline(part)
    w, d = BLANK["width"], BLANK["depth"]
    gy = (lo[1] + hi[1]) / 2
    if side == "left":
        face = lo[0] + spec.press_depth_m
        poly = _clip(poly, (1.0, 0.0), face)
        poly = _clip(poly, (-1.0, 0.0), -(face - w))
    else:
        face = hi[0] - spec.press_depth_m
        poly = _clip(poly, (-1.0, 0.0), -face)
        poly = _clip(poly, (1.0, 0.0), face + w)
    poly = _clip(poly, (0.0, 1.0), gy + d / 2)
    return _clip(poly, (0.0, -1.0), -(gy - d / 2))


def _part_in_blank_volume(part, side, spec) -> float:
    top = float(part.bounds[1, 2])
    tc = BLANK["tip_clearance"]
    height = min(top, tc + BLANK["length"]) - tc
    return _area(_clipped_outline(part, side, spec)) * height


def _blank():
    length, width, depth = BLANK["length"], BLANK["width"], BLANK["depth"]
    return trimesh.creation.box(bounds=[[0, -depth / 2, -width], [length, depth / 2, 0]])


def _pocket(mesh):
    return trimesh.boolean.difference([_blank(), mesh], engine="manifold")


def _inside_convex(points, hull: trimesh.Trimesh, tol=0.0) -> np.ndarray:
    signed = np.einsum(
        "nfk,fk->nf", points[:, None] - hull.triangles[None, :, 0], hull.face_normals
    )
    return signed.max(axis=1) <= tol


def _in_finger_frame(mesh, finger) -> trimesh.Trimesh:
    out = mesh.copy()
    out.apply_transform(np.linalg.inv(np.asarray(finger.report["finger_to_part"])))
    return out


# ---------------------------------------------------------------------------------------------
# Imprint mesh


@pytest.mark.parametrize("side", ["left", "right"])
def test_nominal_imprint_volume_is_blank_minus_part_inside(nominal_pair, part, side):
    finger = nominal_pair[0 if side == "left" else 1]
    mesh, rep = finger.mesh, finger.report
    assert mesh.is_watertight and mesh.is_volume and mesh.body_count == 1
    blank_volume = BLANK["length"] * BLANK["width"] * BLANK["depth"]
    expected_removed = _part_in_blank_volume(part, side, NOMINAL)
    assert expected_removed > 1e-7  # the lever's boss really is pressed in
    np.testing.assert_allclose(mesh.volume, blank_volume - expected_removed, rtol=1e-3)
    np.testing.assert_allclose(blank_volume - mesh.volume, expected_removed, rtol=1e-3)
    np.testing.assert_allclose(rep["removed_volume_m3"], expected_removed, rtol=1e-3)


@pytest.mark.parametrize("side", ["left", "right"])
def test_finger_frames_seat_the_part(nominal_pair, part, side):
    finger = nominal_pair[0 if side == "left" else 1]
    in_part = finger.mesh.copy()
    in_part.apply_transform(np.asarray(finger.report["finger_to_part"]))
    # the seated part does not overlap the finger, and touches it over the imprint
    overlap = trimesh.boolean.intersection([in_part, part], engine="manifold")
    with np.errstate(divide="ignore", invalid="ignore"):  # an empty/degenerate overlap mesh
        overlap_volume = float(overlap.volume) if len(overlap.faces) else 0.0
    assert overlap_volume < 1e-3 * finger.report["removed_volume_m3"]
    lo, hi = part.bounds
    p = NOMINAL.press_depth_m
    flo, fhi = in_part.bounds
    if side == "left":
        np.testing.assert_allclose(fhi[0], lo[0] + p, atol=1e-6)  # grasping face
        np.testing.assert_allclose(flo[0], lo[0] + p - BLANK["width"], atol=1e-6)
    else:
        np.testing.assert_allclose(flo[0], hi[0] - p, atol=1e-6)
        np.testing.assert_allclose(fhi[0], hi[0] - p + BLANK["width"], atol=1e-6)
    np.testing.assert_allclose(flo[2], BLANK["tip_clearance"], atol=1e-6)  # tip above the table
    np.testing.assert_allclose(fhi[2], BLANK["tip_clearance"] + BLANK["length"], atol=1e-6)
    np.testing.assert_allclose(finger.report["jaw_distance_m"], (hi[0] - lo[0]) - 2 * p)


def test_left_and_right_imprints_hold_different_bosses(nominal_pair, part):
    widths = []
    for side, finger in zip(("left", "right"), nominal_pair, strict=True):
        pocket = _pocket(finger.mesh)
        plo, phi = pocket.bounds
        np.testing.assert_allclose(plo[2], -NOMINAL.press_depth_m, atol=1e-6)  # pocket depth
        chord = np.ptp(_clipped_outline(part, side, NOMINAL)[:, 1])
        np.testing.assert_allclose(phi[1] - plo[1], chord, atol=1e-6)
        widths.append(phi[1] - plo[1])
    # circle chords at 3 mm depth: 9.17 mm (R = 5 mm) and 7.75 mm (R = 4 mm); a 20-gon is close
    for r, w in zip(LEVER_BOSS_RADII_M, widths, strict=True):
        p = NOMINAL.press_depth_m
        assert abs(w - 2 * math.sqrt(r**2 - (r - p) ** 2)) < 2e-4
    assert widths[0] - widths[1] > 1e-3
    vl, vr = (f.report["removed_volume_m3"] for f in nominal_pair)
    assert vl > 1.1 * vr


def test_theta_sweep_increases_removed_volume_monotonically(part):
    removed, side_walls = [], []
    for theta_deg in (0.0, 4.0, 8.0, 12.0, 16.0):
        spec = dataclasses.replace(NOMINAL, sweep_theta_rad=math.radians(theta_deg))
        mesh, rep = im.imprint_mesh(part, spec=spec, side="left", **BLANK)
        assert mesh.is_watertight and mesh.body_count == 1
        removed.append(rep["removed_volume_m3"])
        side_walls.append(rep["walls_m"]["side"])
    assert np.all(np.diff(removed) > 1e-10), removed
    assert np.all(np.diff(side_walls) < 0), side_walls


def test_lead_in_keeps_the_seat_and_widens_the_mouth(part):
    """sweep_z_m > 0: copies turned further sit further out, so the seat holds theta = 0."""
    theta, num_z = math.radians(12.0), 3
    base = dataclasses.replace(NOMINAL, sweep_theta_rad=theta, num_sweep_z=num_z)
    nominal_mesh, nominal_rep = im.imprint_mesh(part, spec=NOMINAL, **BLANK)
    results = {}
    for sweep_z in (0.0, 0.001, 0.002):
        spec = dataclasses.replace(base, sweep_z_m=sweep_z)
        mesh, rep = im.imprint_mesh(part, spec=spec, **BLANK)
        results[sweep_z] = (mesh, rep)
    removed = [results[z][1]["removed_volume_m3"] for z in (0.0, 0.001, 0.002)]
    assert removed[0] > removed[1] > removed[2] > nominal_rep["removed_volume_m3"] * 1.01

    def seat_volume(mesh, below):
        slab = trimesh.creation.box(
            bounds=[[0, -BLANK["depth"], -BLANK["width"]], [BLANK["length"], BLANK["depth"], below]]
        )
        v = trimesh.boolean.intersection([_pocket(mesh), slab], engine="manifold")
        return v.volume if len(v.faces) else 0.0

    # deeper than the first withdrawal level only the nominal copy reaches
    below = -(NOMINAL.press_depth_m - 0.002 / num_z) - 1e-5
    seat_nominal = seat_volume(nominal_mesh, below)
    assert seat_nominal > 1e-9
    np.testing.assert_allclose(seat_volume(results[0.002][0], below), seat_nominal, rtol=1e-3)
    assert seat_volume(results[0.0][0], below) > 1.05 * seat_nominal  # plain rotation: loose seat


def test_clearance_offsets_the_part_by_the_clearance(part):
    c = 0.0003
    dilated = im._dilate(part, c)
    assert dilated.is_watertight and dilated.is_volume
    pts, _ = trimesh.sample.sample_surface(dilated, 1500, seed=3)
    d = im.surface_distances(pts, part)
    assert d.min() > 0.98 * c and d.max() < c * (1 + 1e-3)
    removed = []
    for clearance in (0.0, 0.0001, 0.0002):
        spec = dataclasses.replace(NOMINAL, clearance_m=clearance)
        mesh, rep = im.imprint_mesh(part, spec=spec, **BLANK)
        assert mesh.is_watertight and mesh.body_count == 1
        removed.append(rep["removed_volume_m3"])
    # d(removed)/dc ~ wetted area of the imprint (> the face chord area alone)
    assert removed[0] < removed[1] < removed[2]


def test_nonconvex_part_with_clearance_and_sweep():
    outer = trimesh.creation.box(bounds=[[-0.015, -0.005, 0.0], [0.015, 0.005, 0.008]])
    notch = trimesh.creation.box(bounds=[[-0.004, -0.006, -0.001], [0.004, 0.006, 0.005]])
    part = trimesh.boolean.difference([outer, notch], engine="manifold")
    assert part.volume < 0.99 * part.convex_hull.volume
    spec = dataclasses.replace(SWEPT, sweep_theta_rad=math.radians(4.0))
    mesh, rep = im.imprint_mesh(part, spec=spec, **BLANK)
    assert mesh.is_watertight and mesh.body_count == 1
    assert rep["removed_volume_m3"] > rep["nominal_removed_volume_m3"]


def test_export_stl_roundtrip_is_watertight(swept_pair, tmp_path):
    for finger in swept_pair:
        path = im.export_stl(finger, tmp_path / f"{finger.report['side']}.stl")
        loaded = trimesh.load(path)
        assert loaded.is_watertight and loaded.is_volume
        np.testing.assert_allclose(loaded.volume, finger.mesh.volume, rtol=1e-5)
        # also survives trimesh's default processing (vertex merging) in memory
        data = finger.mesh.export(file_type="stl")
        assert trimesh.load(io.BytesIO(data), file_type="stl").is_watertight


def test_sweep_poses_start_nominal_and_scale_with_level():
    spec = im.ImprintSpec(sweep_theta_rad=0.3, num_sweep_theta=3, sweep_z_m=0.002, num_sweep_z=2)
    poses = im.sweep_poses(spec)
    np.testing.assert_allclose(poses[0], [0.0, 0.0])
    # levels s = 1/2, 1: (+-0.15, 0.001), (0, 0.001), (+-0.3, 0.002), (0, 0.002)
    assert len(poses) == 7
    np.testing.assert_allclose(np.abs(poses[:, 0]).max(), 0.3)
    np.testing.assert_allclose(poses[np.argmax(poses[:, 0]), 1], 0.002)
    assert len(im.sweep_poses(im.ImprintSpec())) == 1  # no sweep: the nominal pose only


# ---------------------------------------------------------------------------------------------
# Decomposition


@pytest.mark.parametrize("pair_name", ["nominal_pair", "swept_pair"])
def test_decomposition_respects_bounds_and_matches_the_mesh(request, pair_name):
    spec = NOMINAL if pair_name == "nominal_pair" else SWEPT
    for finger in request.getfixturevalue(pair_name):
        rep = finger.report
        assert 2 <= len(finger.pieces) <= spec.max_pieces
        assert rep["num_pieces"] == len(finger.pieces)
        for piece in finger.pieces:
            assert piece.is_watertight and piece.is_convex
            assert 4 <= len(piece.vertices) <= spec.max_piece_vertices
        # stated bounds: volume within 0.2 %, fills < 5 % of the imprint, surfaces within 0.2 mm
        assert rep["volume_deviation"] < 2e-3
        assert rep["pocket_fill_fraction"] < 0.05
        sd = rep["surface_deviation_m"]
        assert sd["pieces_to_mesh_max"] < 2e-4 and sd["mesh_to_pieces_max"] < 2e-4
        assert sd["pieces_to_mesh_mean"] < 1e-5 and sd["mesh_to_pieces_mean"] < 1e-5
        geoms = im.simulation_geoms(finger)
        assert len(geoms) == len(finger.pieces)
        for v, f in geoms:
            assert v.dtype == np.float32 and v.shape[1] == 3 and f.dtype == np.int32
            assert f.max() < len(v) and len(v) <= spec.max_piece_vertices


def test_simulation_geoms_compile_in_mujoco_with_the_pieces_mass(swept_pair):
    import mujoco

    density = 1000.0
    for finger in swept_pair:
        spec = mujoco.MjSpec()
        body = spec.worldbody.add_body(name="finger")
        body.add_freejoint()
        for i, (v, f) in enumerate(im.simulation_geoms(finger)):
            mesh = spec.add_mesh(name=f"piece{i}")
            mesh.uservert = v.ravel().tolist()
            mesh.userface = f.ravel().tolist()
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"piece{i}", density=density)
        model = spec.compile()
        assert model.nmesh == len(finger.pieces)
        assert model.mesh_vertnum.max() <= SWEPT.max_piece_vertices
        # MuJoCo's mass of the pieces = density x (finger volume - missing + excess + overlaps)
        np.testing.assert_allclose(
            model.body_mass[1], density * finger.report["sum_piece_volumes_m3"], rtol=1e-5
        )
        np.testing.assert_allclose(model.body_mass[1], density * finger.mesh.volume, rtol=2e-3)


@pytest.mark.parametrize("side", [0, 1])
def test_pocket_fill_matches_monte_carlo(nominal_pair, part, side):
    """Fraction of the imprint (= the part inside the blank) occupied by pieces, sampled."""
    finger = nominal_pair[side]
    part_f = _in_finger_frame(part, finger)
    rng = np.random.default_rng(7)
    lo = np.array([0.0, -BLANK["depth"] / 2, -NOMINAL.press_depth_m])
    hi = np.array([BLANK["length"], BLANK["depth"] / 2, 0.0])
    pts = rng.uniform(lo, hi, size=(40000, 3))
    pts = pts[_inside_convex(pts, part_f)]
    assert len(pts) > 2000
    filled = np.zeros(len(pts), dtype=bool)
    for piece in finger.pieces:
        filled |= _inside_convex(pts, piece)
    frac = filled.mean()
    sigma = math.sqrt(max(frac * (1 - frac), 1e-4) / len(pts))
    assert abs(frac - finger.report["pocket_fill_fraction"]) < 4 * sigma + 2e-3


def test_simplified_pieces_are_subsets_and_respect_the_vertex_bound(nominal_pair):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.01)
    simple = im._simplify_hull(sphere.convex_hull, 12)
    assert len(simple.vertices) == 12
    assert np.all(_inside_convex(np.asarray(simple.vertices), sphere.convex_hull, tol=1e-12))
    assert simple.volume < sphere.volume
    # on an imprint: fewer vertices, only material lost (pieces shrink), bound respected
    finger = nominal_pair[0]
    spec = dataclasses.replace(NOMINAL, max_piece_vertices=8, max_surface_deviation_m=0.01)
    pieces, rep = im.decompose_imprint(
        finger.mesh, spec, removed_volume_m3=finger.report["removed_volume_m3"]
    )
    assert max(rep["raw_piece_vertex_counts"]) > 8
    assert all(len(p.vertices) <= 8 for p in pieces)
    assert rep["missing_volume_m3"] > finger.report["missing_volume_m3"]
    assert rep["excess_volume_m3"] <= finger.report["excess_volume_m3"] * (1 + 1e-6) + 1e-15


def test_surface_distances_match_closed_form():
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    pts = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [2.0, 2.0, 1.0], [0.5, 0.2, 0.9]])
    np.testing.assert_allclose(im.surface_distances(pts, box), [1.0, 2.0, math.sqrt(2.0), 0.1])


# ---------------------------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize(
    "field, value",
    [
        ("press_depth_m", 0.0),
        ("press_depth_m", -0.001),
        ("clearance_m", 0.01),
        ("sweep_theta_rad", 2.0),
        ("num_sweep_theta", 0),
        ("num_sweep_z", 1.5),
        ("sweep_z_m", float("nan")),
        ("max_pieces", 0),
        ("max_piece_vertices", 4),
        ("threshold", 0.001),
        ("max_pocket_fill", 1.5),
        ("min_wall_m", -1.0),
        ("num_surface_samples", 10),
    ],
)
def test_spec_out_of_range_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"imprint\.{field} .*allowed"):
        im.ImprintSpec(**{field: value})


def _raises(part, match, spec=NOMINAL, **blank):
    kw = {**BLANK, **blank}
    with pytest.raises(ValueError, match=match):
        im.imprint_mesh(part, spec=spec, **kw)
    with pytest.raises(ValueError, match=match):
        im.imprint_mesh(part, spec=spec, side="right", **kw)


def test_part_end_wider_than_the_finger_names_depth(part):
    _raises(part, r"^depth = .* too small", depth=0.0085)


def test_press_deeper_than_the_blank_names_press_depth(part):
    _raises(part, r"imprint\.press_depth_m .*allowed", width=0.003)
    spec = dataclasses.replace(NOMINAL, press_depth_m=0.02)  # faces would cross
    _raises(part, r"imprint\.press_depth_m .*cross", spec=spec, width=0.03)


def test_part_taller_than_the_finger_names_length(part):
    _raises(part, r"^length = .* too short", length=0.005)


def test_part_below_the_tip_names_tip_clearance(part):
    _raises(part, r"^tip_clearance = .* too large", tip_clearance=0.009)


def test_clearance_through_the_back_names_clearance(part):
    spec = dataclasses.replace(NOMINAL, clearance_m=0.0002)
    im.imprint_mesh(part, spec=NOMINAL, **{**BLANK, "width": 0.0036})  # fits without clearance
    _raises(part, r"imprint\.clearance_m .*back face", spec=spec, width=0.0036)


def test_sweep_through_the_side_names_the_sweep(part):
    im.imprint_mesh(part, spec=NOMINAL, **{**BLANK, "depth": 0.0115})
    spec = dataclasses.replace(NOMINAL, sweep_theta_rad=math.radians(20.0))
    _raises(
        part, r"sweep \(imprint\.sweep_theta_rad.*cuts the blank through", spec=spec, depth=0.0115
    )


def test_sweep_through_the_back_names_the_sweep():
    # a square-ended part: turning it swings its corners deeper into the blank
    part = trimesh.creation.box(bounds=[[-0.015, -0.005, 0.0], [0.015, 0.005, 0.008]])
    im.imprint_mesh(part, spec=NOMINAL, **{**BLANK, "width": 0.004})
    spec = dataclasses.replace(NOMINAL, sweep_theta_rad=math.radians(15.0), num_sweep_theta=3)
    with pytest.raises(ValueError, match=r"sweep \(imprint\.sweep_theta_rad.*back face"):
        im.imprint_mesh(part, spec=spec, **{**BLANK, "width": 0.004})


def test_bad_part_and_side_are_rejected(part):
    lifted = part.copy()
    lifted.apply_translation([0.0, 0.0, 0.002])
    with pytest.raises(ValueError, match="bottom at z = 0"):
        im.imprint_mesh(lifted, spec=NOMINAL, **BLANK)
    open_mesh = trimesh.Trimesh(part.vertices, part.faces[:-2])
    with pytest.raises(ValueError, match="watertight"):
        im.imprint_mesh(open_mesh, spec=NOMINAL, **BLANK)
    with pytest.raises(ValueError, match="side"):
        im.imprint_mesh(part, spec=NOMINAL, side="middle", **BLANK)
    with pytest.raises(ValueError, match=r"^width = .*allowed"):
        im.imprint_mesh(part, spec=NOMINAL, **{**BLANK, "width": -0.01})


def test_too_many_pieces_names_max_pieces(nominal_pair):
    spec = dataclasses.replace(NOMINAL, max_pieces=2)
    with pytest.raises(ValueError, match=r"imprint\.max_pieces = 2 is exceeded"):
        im.decompose_imprint(nominal_pair[0].mesh, spec)


def test_coarse_decomposition_filling_the_imprint_names_threshold(nominal_pair):
    finger = nominal_pair[0]
    spec = dataclasses.replace(NOMINAL, threshold=0.05)  # ~2 mm concavity allowed: fills ~30 %
    with pytest.raises(ValueError, match=r"fill .* lower imprint\.threshold"):
        im.decompose_imprint(
            finger.mesh, spec, removed_volume_m3=finger.report["removed_volume_m3"]
        )


def test_simplification_missing_the_surface_names_max_piece_vertices(nominal_pair):
    finger = nominal_pair[0]
    spec = dataclasses.replace(NOMINAL, max_piece_vertices=8)
    with pytest.raises(
        ValueError, match=r"miss the imprint surface .* imprint\.max_piece_vertices"
    ):
        im.decompose_imprint(
            finger.mesh, spec, removed_volume_m3=finger.report["removed_volume_m3"]
        )
