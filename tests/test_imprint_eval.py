"""Imprint fingers evaluated like any other design: the mesh-finger scene, both engines, the
`mjxgrip align` outputs and bad input through the config path.

The imprint pair of the default task (`finger.kind = "imprint"`, default imprint settings) is built
once per module (about 10 s); the physics tests run on the C engine, the MJX oracle test on a
short schedule is marked slow (MJX compiles one collision function per distinct mesh: about 3 min
on a 2-core CPU).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import trimesh

from mjxgrip import config, geometry, grasp, scene

DEG = math.pi / 180


@pytest.fixture(scope="module")
def task():
    return config.TaskSpec(finger=config.FingerSpec(kind="imprint"))


@pytest.fixture(scope="module")
def part(task):
    return geometry.load_part(task.part)


@pytest.fixture(scope="module")
def imprint_scene(task, part):
    return scene.build_imprint_scene(task, part)


def _batch(finger_spec):
    p = geometry.FingerParams.from_spec(finger_spec)
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[None], p)


def _run_c(sc, task, perts):
    """Nominal grasp first, then `perts`; outcomes relative to the nominal grasp."""
    perts = np.concatenate([np.zeros((1, 3), np.float32), np.asarray(perts, np.float32)])
    params = _batch(task.finger)
    snaps = grasp.simulate_c(sc, task, params, perts)
    return grasp.classify(sc, task, snaps, params.stroke), snaps


# ---------------------------------------------------------------------------------------------
# Scene


def test_mesh_scene_places_the_pieces_in_the_finger_frames(imprint_scene):
    """Each piece is one mesh geom of its finger body, in the finger collision class, and MuJoCo's
    (re-centred) mesh put back by the geom pose gives exactly the piece's vertices."""
    sc, fingers = imprint_scene
    m = sc.model
    assert sc.mesh_fingers and sc.cut == "mesh"
    for side, finger in enumerate(fingers):
        ids = sc.finger_geom_ids[side]
        assert len(ids) == len(finger.pieces) == finger.report["num_pieces"]
        for gid, piece in zip(ids, finger.pieces, strict=True):
            assert m.geom_type[gid] == mujoco.mjtGeom.mjGEOM_MESH
            assert m.geom_bodyid[gid] == sc.finger_body_ids[side]
            assert (m.geom_contype[gid], m.geom_conaffinity[gid]) == (2, 0)
            mid = m.geom_dataid[gid]
            adr, num = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, m.geom_quat[gid])
            verts = m.mesh_vert[adr : adr + num] @ rot.reshape(3, 3).T + m.geom_pos[gid]
            want = np.asarray(piece.vertices)
            assert num == len(want)
            dist = np.linalg.norm(verts[:, None] - want[None], axis=-1)
            assert dist.min(axis=1).max() < 1e-6 and dist.min(axis=0).max() < 1e-6
    # no finger boxes left in the model: table + part hulls + pieces
    num_pieces = sum(len(f.pieces) for f in fingers)
    assert m.ngeom == 1 + len(sc.part.hulls) + num_pieces


def test_mesh_scene_design_fields_touch_only_bodies_joints_and_actuators(task, imprint_scene):
    sc, _ = imprint_scene
    p = geometry.FingerParams.from_spec(task.finger)
    fields = scene.design_fields(sc, p)
    assert set(fields) == {"body_pos", "jnt_range", "actuator_forcerange"}
    with pytest.raises(ValueError, match="geom_size"):
        scene._field_index(sc, "geom_size")
    # another jaw, stroke and force, and a length the meshes were not made for
    q = p._replace(
        jawdist=jnp.float32(0.004),
        stroke=jnp.float32(0.04),
        force=jnp.float32(7.0),
        length=jnp.float32(0.06),
    )
    m = scene.apply_design_c(sc, q)
    for name in ("geom_size", "geom_pos", "geom_quat", "geom_rbound", "geom_aabb"):
        np.testing.assert_array_equal(getattr(m, name), getattr(sc.model, name))
    left, right = sc.finger_body_ids
    np.testing.assert_allclose(m.body_pos[left], [-0.022, 0.0, 0.040], atol=1e-7)
    np.testing.assert_allclose(m.body_pos[right], [0.022, 0.0, 0.040], atol=1e-7)
    np.testing.assert_allclose(m.jnt_range[sc.finger_joint_ids[0]], [0.0, 0.02], atol=1e-7)
    np.testing.assert_allclose(
        m.actuator_forcerange[sc.finger_actuator_ids[1]], [-7.0, 7.0], rtol=1e-6
    )
    # the MJX path batches the same fields and leaves the geoms unbatched
    from mujoco import mjx

    mx = mjx.put_model(sc.model)
    both = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), p, q)
    bm, axes = scene.apply_designs_mjx(mx, sc, both)
    assert axes.geom_size is None and axes.geom_pos is None and axes.body_pos == 0
    np.testing.assert_allclose(np.asarray(bm.body_pos)[1, left], [-0.022, 0.0, 0.040], atol=1e-7)
    np.testing.assert_allclose(np.asarray(bm.body_pos)[0, left], [-0.025, 0.0, 0.040], atol=1e-7)


def test_box_scene_refuses_an_imprint_task(task, part):
    with pytest.raises(config.ConfigError, match="finger.kind = 'imprint'"):
        scene.build_scene(task, part)


# ---------------------------------------------------------------------------------------------
# Physics (C engine)


def test_centred_grasp_holds_the_part_in_its_seat(task, imprint_scene):
    """Step the centred grasp: both imprints touch the part at the end of the hold, the part is
    lifted and at rest, and it sits where the imprint was made: its grasp point on the hand axis,
    unturned, with little interpenetration."""
    sc, fingers = imprint_scene
    m = scene.apply_design_c(sc, geometry.FingerParams.from_spec(task.finger))
    d = mujoco.MjData(m)
    qpos, act, _ = grasp.start_state(
        sc, geometry.FingerParams.from_spec(task.finger), np.zeros((1, 3))
    )
    d.qpos[:], d.act[:] = qpos[0], act[0]
    for u in grasp.control_schedule(task):
        d.ctrl[:] = u
        mujoco.mj_step(m, d)
    part_geoms = {i for i in range(m.ngeom) if m.geom_bodyid[i] == sc.part_body_id}
    touching = [False, False]
    pen = 0.0
    for c in d.contact[: d.ncon]:
        pair = {int(c.geom1), int(c.geom2)}
        if pair & part_geoms and c.dist < 0:
            pen = max(pen, -c.dist)
            for side in (0, 1):
                touching[side] |= bool(pair & set(sc.finger_geom_ids[side]))
    assert touching == [True, True]
    assert pen < 0.5e-3
    a = sc.part_qpos_adr
    assert d.qpos[a + 2] > 0.9 * task.sim.lift_mm * 1e-3
    v = sc.part_dof_adr  # velocities are indexed by dof, not by qpos address
    assert np.abs(d.qvel[v : v + 3] - [0, 0, d.qvel[sc.lift_dof_adr]]).max() < 1e-3
    grasp_x, grasp_y = fingers[0].report["grasp_point_m"]
    assert abs(d.qpos[a] + grasp_x) < 0.1e-3 and abs(d.qpos[a + 1] + grasp_y) < 0.1e-3
    yaw = 2 * math.atan2(d.qpos[a + 6], d.qpos[a + 3])
    assert abs(yaw) < 0.5 * DEG
    # The jaws stopped at the seat. The imprint is the part grown by the clearance c, so the
    # faces are at most jaw_distance apart (touching at once) and at least jaw_distance - 2 c
    # (sunk to the pocket's bottom on both sides), less the contact penetration; where in
    # between is up to friction: a part that touches a pocket's curved wall a little off its
    # axis sticks there (Coulomb friction), it does not creep to the bottom.
    opening = (task.finger.jawdist_mm + task.finger.stroke_mm) * 1e-3
    faces = opening - 2 * d.qpos[sc.finger_qpos_adr[0]]
    clearance = task.finger.clearance_mm * 1e-3
    seat = fingers[0].report["jaw_distance_m"] - 2 * clearance
    assert -0.3e-3 < faces - seat <= 2 * clearance
    out, _ = _run_c(sc, task, np.zeros((0, 3)))
    assert int(out.status[0, 0]) == grasp.Status.SUCCESS and bool(out.aligned[0, 0])


# lateral and angular errors inside the imprint's capture range, and one combination
PERTS = np.array(
    [
        (0.0, 2e-3, 0.0),
        (0.0, -2e-3, 0.0),
        (0.0, 0.0, 6 * DEG),
        (0.0, 0.0, -6 * DEG),
        (2e-3, 1e-3, 3 * DEG),
    ],
    np.float32,
)


@pytest.fixture(scope="module")
def imprint_and_flat(task, part, imprint_scene):
    sc, _ = imprint_scene
    out_i, _ = _run_c(sc, task, PERTS)
    flat_task = dataclasses.replace(
        task, finger=dataclasses.replace(task.finger, kind="param", cut="flat")
    )
    out_f, _ = _run_c(scene.build_scene(flat_task, part), flat_task, PERTS)
    return out_i, out_f


def test_imprint_aligns_errors_the_flat_finger_keeps(imprint_and_flat):
    out_i, out_f = imprint_and_flat
    assert np.asarray(out_i.aligned[0]).all()  # nominal + all five perturbations
    assert not np.asarray(out_f.aligned[0, 1:]).any()
    # The flat jaws leave a lateral error where it was (within 0.3 mm); the imprint removes it
    # to within the 0.5 mm tolerance, and the angle to within 1 degree.
    err_f = np.asarray(out_f.error[0])
    assert np.all(np.abs(np.abs(err_f[1:3, 1]) - 2e-3) < 0.3e-3)
    err_i = np.asarray(out_i.error[0])
    assert np.abs(err_i[1:, 1]).max() < 0.5e-3 and np.abs(err_i[1:, 2]).max() < 1 * DEG


@pytest.mark.slow
def test_mjx_matches_c_on_the_imprint_scene(task, part, imprint_scene):
    """Oracle test on a short schedule: the same pieces in a scene of the short task."""
    from mujoco import mjx

    _, fingers = imprint_scene
    from mjxgrip import imprint

    sim = config.SimSpec(close_s=0.2, lift_s=0.08, hold_s=0.02, lift_mm=6.0)
    short = dataclasses.replace(task, sim=sim)
    meshes = tuple(imprint.simulation_geoms(f) for f in fingers)
    sc = scene.build_scene(short, part, finger_meshes=meshes)
    perts = np.array([[0, 0, 0], [0, 1.5e-3, 0], [0, 0, 4 * DEG]], np.float32)
    params = geometry.FingerParams.from_spec(short.finger)
    batch = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], params)
    bm, axes = scene.apply_designs_mjx(mjx.put_model(sc.model), sc, batch)
    m = jax.jit(lambda mm, p: grasp.simulate_mjx(mm, axes, sc, short, p))(bm, jnp.asarray(perts))
    c = grasp.simulate_c(sc, short, jax.tree_util.tree_map(np.asarray, batch), perts)
    om = grasp.classify(sc, short, m, batch.stroke)
    oc = grasp.classify(sc, short, c, np.asarray(batch.stroke))
    held = lambda o: np.isin(np.asarray(o.status), [grasp.Status.SUCCESS, grasp.Status.SLIPPED])  # noqa: E731
    assert held(oc).all()
    np.testing.assert_array_equal(held(om), held(oc))
    err = np.abs(np.asarray(om.in_hand) - np.asarray(oc.in_hand))
    assert err[..., :2].max() < 0.3e-3 and err[..., 2].max() < 1 * DEG


# ---------------------------------------------------------------------------------------------
# mjxgrip align


GRID = [
    "perturb.x_mm=[-2.0, 2.0, 3]",
    "perturb.y_mm=[-2.0, 2.0, 3]",
    "perturb.theta_deg=[-6.0, 6.0, 3]",
    "engine.engine=c",
]
# a cheaper imprint (no sweep) keeps this plumbing test short
CHEAP_IMPRINT = [
    "finger.kind=imprint",
    "finger.sweep_theta_deg=0",
    "finger.sweep_z_mm=0",
    "finger.clearance_mm=0",
]


def _align(tmp_path, name, sets):
    from mjxgrip import cli

    out = tmp_path / name
    argv = ["align", "--quiet", "--out", str(out)]
    for s in GRID + sets:
        argv += ["--set", s]
    assert cli.main(argv) == 0
    return out


def test_align_cli_writes_the_same_outputs_for_an_imprint_finger(tmp_path):
    param = _align(tmp_path, "param", [])
    imp = _align(tmp_path, "imprint", CHEAP_IMPRINT)
    mp = json.loads((param / "metrics.json").read_text())
    mi = json.loads((imp / "metrics.json").read_text())

    def pictures(m):  # the grasp pictures metrics.json lists (render.outcome_pictures)
        files = {
            v.get(k) for v in m["pictures"].values() if isinstance(v, dict) for k in ("png", "gif")
        }
        return files - {None}

    base = {"outcome_map.png", "outcomes.csv", "metrics.json"}
    assert {"grasp_nominal.png", "grasp_nominal.gif"} <= pictures(mp)
    assert {"grasp_nominal.png", "grasp_nominal.gif"} <= pictures(mi)
    assert {p.name for p in param.iterdir()} == base | {"finger.stl"} | pictures(mp)
    expected = base | {"finger_left.stl", "finger_right.stl"} | pictures(mi)
    assert {p.name for p in imp.iterdir()} == expected
    assert set(mi) == set(mp) | {"imprint"}
    assert set(mi["finger"]) == set(mp["finger"])
    assert set(mi["capability_box"]) == set(mp["capability_box"])
    assert mi["config"]["finger"]["kind"] == "imprint" and mi["num_grasps"] == 27
    assert sum(mi["status_counts"].values()) == 27
    rows_p = list(csv.reader((param / "outcomes.csv").read_text().splitlines()))
    rows_i = list(csv.reader((imp / "outcomes.csv").read_text().splitlines()))
    assert rows_i[0] == rows_p[0] and len(rows_i) == len(rows_p) == 28
    assert [r[:3] for r in rows_i] == [r[:3] for r in rows_p]  # the same grid, same order
    aligned = np.array([int(r[4]) for r in rows_i[1:]])
    assert aligned.mean() == pytest.approx(mi["alignment_rate"], abs=1e-6)
    assert aligned[13] == 1  # the centre of the grid
    # both STLs (mm) are watertight and are the reported fingers
    for side in ("left", "right"):
        mesh = trimesh.load(imp / f"finger_{side}.stl")
        assert mesh.is_watertight
        rep = mi["imprint"][side]
        assert mesh.volume == pytest.approx(rep["volume_mm3"], rel=1e-4)
        assert rep["num_pieces"] == len(rep["piece_vertex_counts"]) <= 24
        assert rep["volume_deviation"] < 2e-3 and rep["pocket_fill_fraction"] < 0.1
        assert rep["surface_deviation_mm"]["mesh_to_pieces_max"] < 0.25
        # faces apart at the seat: the lever's 37 mm less twice the 3.5 mm press depth
        assert rep["jaw_distance_mm"] == pytest.approx(30.0, abs=1e-6)
    left, right = (mi["imprint"][s]["volume_mm3"] for s in ("left", "right"))
    assert mi["finger"]["volume_mm3"] == pytest.approx((left + right) / 2)
    assert left != right  # the two bosses differ (R 5 and 4 mm)
    blank = 40 * 12 * 20
    assert blank - 300 < left < blank and mi["finger"]["volume_index"] == pytest.approx(
        1 - mi["finger"]["volume_mm3"] / (2 * blank)
    )


# ---------------------------------------------------------------------------------------------
# Bad input through the config path


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("finger.kind=claw", "finger.kind"),
        ("finger.press_depth_mm=0", "finger.press_depth_mm"),
        ("finger.clearance_mm=6", "finger.clearance_mm"),
        ("finger.sweep_theta_deg=-1", "finger.sweep_theta_deg"),
        ("finger.num_sweep_z=0", "finger.num_sweep_z"),
        ("finger.max_pieces=65", "finger.max_pieces"),
        ("finger.max_piece_vertices=4", "finger.max_piece_vertices"),
    ],
)
def test_out_of_range_imprint_settings_name_the_key(override, key):
    with pytest.raises(config.ConfigError, match=key.replace(".", r"\.")):
        config.load_task(overrides=[override])


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        # the part's end does not fit the blank: pressed through the back face, or wider than it
        (["finger.press_depth_mm=11.8"], "finger.press_depth_mm"),
        (["finger.depth_mm=9"], "finger.depth_mm"),
        # the sweep turns the part's end out through the side faces (30 deg about the grasp
        # point move the R 5 mm boss 6.8 mm sideways while it stays 1.7 mm deep in the blank)
        (
            [
                "finger.sweep_theta_deg=30",
                "finger.sweep_z_mm=0",
                "finger.num_sweep_theta=3",
                "finger.num_sweep_z=1",
            ],
            "finger.sweep_theta_deg",
        ),
        # the decomposition needs more pieces than allowed
        (
            ["finger.max_pieces=3", "finger.sweep_theta_deg=0", "finger.sweep_z_mm=0"],
            "finger.max_pieces",
        ),
        # the jaws cannot close to the seat, or cannot open around the part
        (["finger.jawdist_mm=31"], "finger.jawdist_mm"),
        (["finger.stroke_mm=30"], "finger.stroke_mm"),
    ],
)
def test_imprint_that_cannot_be_built_names_the_key(overrides, key, part):
    task = config.load_task(overrides=["finger.kind=imprint", *overrides])
    with pytest.raises(config.ConfigError, match=key.replace(".", r"\.")):
        scene.build_imprint_scene(task, part)
