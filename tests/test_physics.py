"""Contact physics against rigid-body Coulomb mechanics (C MuJoCo, CPU).

Closed forms (BACKGROUND.md, "Contact physics the alignment capability must honour"), with
alpha = half the V angle, mu = finger friction, r = boss radius, d = groove depth:
- a round boss that first touches the groove's mouth corner is drawn in only while
  |dy| < m - r sin(atan mu), m = d tan(alpha); a groove with mu >= cot(alpha) is self-locking and
  centres nothing;
- a part on a plane tilted by theta stays below atan(mu) and slides with g (sin - mu cos) above;
- a V-groove holds a part against gravity and the lift's acceleration from
  F_min = m (g + a) sin(alpha) / (2 mu);
- once held, outcomes depend neither on the grip force nor on the part's mass.
"""

from __future__ import annotations

import math

import jax
import mujoco
import numpy as np
import pytest
import trimesh

from mjxgrip import config, geometry, grasp
from mjxgrip import scene as scene_lib

G = 9.81


def _params(task):
    p = geometry.FingerParams.from_spec(task.finger)
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[None], p)


def _rollouts(task, perts, part=None):
    """C-engine rollouts of the task's finger: (scene, snapshots, outcomes vs perts[0])."""
    sc = scene_lib.build_scene(task, part)
    params = _params(task)
    snaps = grasp.simulate_c(sc, task, params, np.asarray(perts, np.float32))
    out = grasp.classify_host(sc, task, snaps, params.stroke, nominal=0)
    return sc, snaps, out


@pytest.fixture(scope="module")
def boss(tmp_path_factory):
    """A steel cylinder of radius 5 mm, 8 mm tall (a 64-gon), as a mesh part."""
    path = tmp_path_factory.mktemp("boss") / "boss.stl"
    trimesh.creation.cylinder(radius=5.0, height=8.0, sections=64).export(path)
    spec = ["part.kind=mesh", f"part.path={path}", "part.max_hull_vertices=128"]
    task = config.load_task(None, spec)
    return spec, geometry.load_part(task.part)


def expected_capture_mm(angle_deg, depth_mm, mu, r_mm, tol_mm):
    """Largest lateral offset that ends within `tol_mm` of the seat: the closed form above, or,
    for a self-locking groove (which centres nothing), the offsets already within tolerance."""
    alpha = math.radians(angle_deg / 2)
    if mu >= 1.0 / math.tan(alpha):
        return tol_mm
    return depth_mm * math.tan(alpha) - r_mm * math.sin(math.atan(mu))


# (V angle deg, depth mm, friction): two self-locking grooves, and V90 captures that shrink with
# friction (3.06, 1.38 mm, then self-locking)
GROOVES = [
    (90, 4.5, 0.3),
    (90, 4.5, 0.8),
    (90, 4.5, 1.2),
    (60, 6.0, 0.5),
    (120, 4.5, 0.5),
    (120, 4.5, 0.8),
]


def test_lateral_capture_follows_coulomb_closed_form(boss):
    """Measured capture (the largest lateral offset up to which every grasp ends within
    tolerance) within +-0.5 mm of the closed form: every offset up to E - 0.5 mm ends aligned
    (sampled every 0.5 mm) and E + 0.5 mm does not; a self-locking groove leaves larger offsets
    where they were."""
    spec, part = boss
    for angle, depth, mu in GROOVES:
        task = config.load_task(
            None,
            spec
            + [
                f"finger.cutangle_deg={angle}",
                f"finger.cutdepth_mm={depth}",
                f"sim.friction_finger={mu}",
            ],
        )
        tol = task.align.tol_y_mm
        expected = expected_capture_mm(angle, depth, mu, 5.0, tol)
        inside = np.append(np.arange(0.0, expected - 0.5, 0.5), expected - 0.5)
        outside = [expected + 0.5] + ([2.0, 3.0] if expected == tol else [])
        dys = np.concatenate([inside[inside >= 0], outside])
        perts = np.stack([np.zeros_like(dys), dys * 1e-3, np.zeros_like(dys)], -1)
        _, _, out = _rollouts(task, perts, part)
        err_mm = np.abs(out.error[0, :, 1]) * 1e3
        ok = (err_mm <= tol) & (out.status[0] == grasp.Status.SUCCESS)
        n_in = int((inside >= 0).sum())
        case = (angle, depth, mu, expected, dys.round(2).tolist(), err_mm.round(2).tolist())
        assert ok[:n_in].all() and not ok[n_in], case
        if expected == tol:  # self-locking: nothing is drawn in by more than the tolerance
            assert np.all(err_mm[n_in:] >= dys[n_in:] - tol), case


def _free_part_model(task, tilt_rad):
    """The scene with gravity turned by `tilt_rad` about x: the table becomes a plane tilted by
    that angle, down-slope along -y; the open fingers are clear of the part."""
    sc = scene_lib.build_scene(task)
    m = sc.model
    m.opt.gravity[:] = (0.0, -G * math.sin(tilt_rad), -G * math.cos(tilt_rad))
    d = mujoco.MjData(m)
    d.qpos[sc.lift_qpos_adr] = 0.02
    d.ctrl[:] = (0.02, 0.0, 0.0)
    return sc, m, d


@pytest.mark.parametrize("tilt_deg", [10.0, 15.0])
def test_part_sticks_on_a_plane_below_the_friction_angle(tilt_deg):
    task = config.load_task()
    assert tilt_deg < math.degrees(math.atan(task.sim.friction_table))
    sc, m, d = _free_part_model(task, math.radians(tilt_deg))
    a = sc.part_qpos_adr
    mujoco.mj_step(m, d, nstep=int(0.1 / m.opt.timestep))  # settle on the table
    start = d.qpos[a : a + 3].copy()
    mujoco.mj_step(m, d, nstep=int(1.0 / m.opt.timestep))
    assert np.abs(d.qpos[a : a + 3] - start).max() < 1e-4


@pytest.mark.parametrize("tilt_deg", [25.0, 35.0])
def test_part_slides_on_a_plane_above_the_friction_angle(tilt_deg):
    task = config.load_task()
    mu = task.sim.friction_table
    th = math.radians(tilt_deg)
    sc, m, d = _free_part_model(task, th)
    a = sc.part_qpos_adr
    mujoco.mj_step(m, d, nstep=int(0.05 / m.opt.timestep))
    t, y = [], []
    for _ in range(100):
        mujoco.mj_step(m, d, nstep=2)
        t.append(d.time)
        y.append(d.qpos[a + 1])
    accel = -2.0 * np.polyfit(np.asarray(t), np.asarray(y), 2)[0]
    expected = G * (math.sin(th) - mu * math.cos(th))
    assert accel == pytest.approx(expected, rel=0.05)


def _wedge_minimum_n(task, sc):
    """F_min = m (g + a) sin(alpha) / (2 mu) for the task's V finger and the schedule's peak lift
    acceleration (the cosine ramp's (pi / T)^2 L / 2)."""
    mass = float(sc.model.body_mass[sc.part_body_id])
    lift_acc = (math.pi / task.sim.lift_s) ** 2 * task.sim.lift_mm * 1e-3 / 2
    alpha = math.radians(task.finger.cutangle_deg / 2)
    return mass * (G + lift_acc) * math.sin(alpha) / (2 * task.sim.friction_finger)


def test_wedge_holds_above_its_minimum_force_and_not_below():
    task = config.load_task()
    f_min = _wedge_minimum_n(task, scene_lib.build_scene(task))
    perts = np.zeros((1, 3), np.float32)
    for factor in (2.0, 0.4):
        held = config.apply_overrides(task, {"finger": {"force_n": factor * f_min}})
        sc, snaps, out = _rollouts(held, perts)
        a, h = sc.part_qpos_adr, sc.lift_qpos_adr
        rel_lift = snaps.qpos_lift[0, 0, a : a + 3] - [0, 0, snaps.qpos_lift[0, 0, h]]
        rel_hold = snaps.qpos_hold[0, 0, a : a + 3] - [0, 0, snaps.qpos_hold[0, 0, h]]
        if factor > 1:
            assert out.status[0, 0] == grasp.Status.SUCCESS, factor
            assert np.abs(rel_hold - rel_lift).max() < 1e-4, (factor, rel_hold - rel_lift)
        else:
            assert out.status[0, 0] in (
                grasp.Status.SLIPPED,
                grasp.Status.DROPPED,
                grasp.Status.NOT_LIFTED,
            ), factor


def _contact_frictions(task):
    """Sliding friction of the finger<->part and part<->table contacts over a grasp's close."""
    sc = scene_lib.build_scene(task)
    m = sc.model
    d = mujoco.MjData(m)
    qpos, act, _ = grasp.start_state(
        sc, geometry.FingerParams.from_spec(task.finger), np.zeros((1, 3))
    )
    d.qpos[:], d.act[:] = qpos[0], act[0]
    ctrl = grasp.control_schedule(task)
    na, nc, _, _ = grasp.phase_steps(task)
    fingers = set(sc.finger_geom_ids[0] + sc.finger_geom_ids[1])
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
    out = {"finger": set(), "table": set()}
    for u in ctrl[: na + nc]:
        d.ctrl[:] = u
        mujoco.mj_step(m, d)
        for c in d.contact[: d.ncon]:
            pair = {int(c.geom1), int(c.geom2)}
            kind = "finger" if pair & fingers else "table" if table in pair else None
            out[kind].add(round(float(c.friction[0]), 6))
    return out


def test_friction_keys_set_their_own_contact_pair_only():
    base = config.load_task()
    ref = _contact_frictions(base)
    assert ref == {"finger": {0.4}, "table": {0.3}}
    # a finger friction below the table's is no longer replaced by the larger value
    low = _contact_frictions(config.apply_overrides(base, {"sim": {"friction_finger": 0.1}}))
    assert low == {"finger": {0.1}, "table": {0.3}}
    high = _contact_frictions(config.apply_overrides(base, {"sim": {"friction_table": 1.5}}))
    assert high == {"finger": {0.4}, "table": {1.5}}


# A grid with aligned and misaligned grasps on the default finger (not used by other tests)
GRID = {"x_mm": (-2.0, 2.0, 3), "y_mm": (-2.0, 2.0, 5), "theta_deg": (-8.0, 8.0, 5)}


def _grid_aligned(**sections):
    task = config.load_task()
    task = config.apply_overrides(task, {"perturb": GRID, **sections})
    perts, shape = grasp.grid_perturbations(task.perturb)
    sc = scene_lib.build_scene(task)
    params = _params(task)
    snaps = grasp.simulate_c(sc, task, params, perts)
    out = grasp.classify_host(sc, task, snaps, params.stroke, nominal=grasp.grid_centre(shape))
    return np.asarray(out.aligned[0]), np.asarray(out.status[0])


@pytest.fixture(scope="module")
def reference_grid():
    return _grid_aligned()


def test_reference_grid_mixes_outcomes(reference_grid):
    aligned, status = reference_grid
    assert 0.1 < aligned.mean() < 0.9  # otherwise the agreement tests below prove nothing
    assert not (status == grasp.Status.SIM_FAILURE).any()


@pytest.mark.parametrize("force_n", [5.0, 80.0])
def test_outcomes_do_not_depend_on_grip_force(reference_grid, force_n):
    aligned, status = _grid_aligned(finger={"force_n": force_n})
    assert not (status == grasp.Status.SIM_FAILURE).any()
    assert (aligned == reference_grid[0]).mean() >= 0.95


@pytest.mark.parametrize("density", [785.0, 25000.0])  # a 2 g and a 63 g lever
def test_outcomes_do_not_depend_on_part_mass(reference_grid, density):
    aligned, status = _grid_aligned(part={"density_kg_m3": density})
    assert not (status == grasp.Status.SIM_FAILURE).any()
    assert (aligned == reference_grid[0]).mean() >= 0.95


def test_outcomes_converged_in_time(reference_grid):
    task = config.load_task()
    aligned, _ = _grid_aligned(sim={"timestep_s": task.sim.timestep_s / 2})
    assert (aligned == reference_grid[0]).mean() >= 0.97


# ---------------------------------------------------------------------------------------------
# Outcome labels that say what happened (issue 59), on the same physics


def _one(overrides, perts):
    task = config.load_task(None, overrides)
    sc, snaps, out = _rollouts(task, perts)
    return task, sc, snaps, out


def test_slip_along_the_fingers_is_a_slip():
    """A 63 g lever at friction 0.3 needs F_min = 0.85 N (the V-groove's wedge): at 0.75 N it
    slides down in the hand during the lift (z), which is not a success; at 2 N it is held."""
    heavy = ["part.density_kg_m3=25000", "sim.friction_finger=0.3"]
    task, sc, snaps, out = _one(heavy + ["finger.force_n=0.75"], np.zeros((1, 3)))
    assert _wedge_minimum_n(task, sc) > 0.75
    # it slides down through the fingers: slipped, or out of the hand before it rose by half
    # the lift (never grasped)
    slid = (grasp.Status.SLIPPED, grasp.Status.DROPPED, grasp.Status.NOT_LIFTED)
    assert out.status[0, 0] in slid
    a, h = sc.part_qpos_adr, sc.lift_qpos_adr
    z_close = snaps.qpos_close[0, 0, a + 2] - snaps.qpos_close[0, 0, h]
    z_hold = snaps.qpos_hold[0, 0, a + 2] - snaps.qpos_hold[0, 0, h]
    assert z_close - z_hold > task.align.tol_z_mm * 1e-3  # it went down in the hand
    _, _, _, out = _one(heavy + ["finger.force_n=2"], np.zeros((1, 3)))
    assert out.status[0, 0] == grasp.Status.SUCCESS and abs(out.err_z[0, 0]) < 1e-4


def test_held_parts_are_settled_over_the_hold_window():
    """Every success of a grid is at rest in the hand over the hold window, with a margin of
    more than 10x under each settled bound (the bounds flag a rattle, not creep)."""
    task = config.apply_overrides(config.load_task(), {"perturb": GRID})
    perts, _ = grasp.grid_perturbations(task.perturb)
    _, snaps, out = _rollouts(task, np.concatenate([np.zeros((1, 3)), perts]))
    ok = np.asarray(out.status[0]) == grasp.Status.SUCCESS
    assert ok.mean() > 0.9
    bound = np.array(
        [grasp.SETTLED_SPEED_M_S, grasp.SETTLED_ANG_SPEED_RAD_S, grasp.SETTLED_JAW_TRAVEL_M]
    )
    assert np.all(np.asarray(snaps.hold_motion[0])[ok] < bound / 10)


def test_a_grasp_still_moving_in_the_hand_is_unsettled_never_success():
    """The settled test on the engines' hold-window record: each bound alone makes a lifted,
    held, unslipped grasp UNSETTLED (and not aligned)."""
    task = config.load_task()
    sc, snaps, out = _rollouts(task, np.zeros((1, 3)))
    assert out.status[0, 0] == grasp.Status.SUCCESS
    params = _params(task)
    for k, bound in enumerate(
        (grasp.SETTLED_SPEED_M_S, grasp.SETTLED_ANG_SPEED_RAD_S, grasp.SETTLED_JAW_TRAVEL_M)
    ):
        motion = np.asarray(snaps.hold_motion).copy()
        motion[..., k] = 2 * bound
        moving = snaps._replace(hold_motion=motion)
        o = grasp.classify_host(sc, task, moving, params.stroke, nominal=0)
        assert o.status[0, 0] == grasp.Status.UNSETTLED and not o.aligned[0, 0], k


def test_never_grasped_is_told_apart_from_dropped():
    """Too small a force (below the wedge minimum): the jaws close on the part but it never
    leaves the table (NOT_LIFTED); open jaws narrower than the displaced part: a finger would
    land on it (APPROACH_COLLISION), found before any contact."""
    task, sc, _, out = _one(["finger.force_n=0.06"], np.zeros((1, 3)))
    assert 0.06 < _wedge_minimum_n(task, sc)
    assert out.status[0, 0] == grasp.Status.NOT_LIFTED
    # jaws open to 40 mm around a 37 mm lever: a 3 mm shift along the closing axis collides
    _, sc, snaps, out = _one(["finger.stroke_mm=40"], [(0, 0, 0), (3e-3, 0, 0)])
    assert out.status[0, 0] == grasp.Status.SUCCESS
    assert out.status[0, 1] == grasp.Status.APPROACH_COLLISION
    x = np.concatenate([np.asarray(h.vertices)[:, 0] for h in sc.part.hulls])
    assert snaps.jaw_clearance[0, 1] == pytest.approx(20e-3 - np.abs(x + 3e-3).max(), abs=1e-6)
