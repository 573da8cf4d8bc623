"""Grasp physics on the C MuJoCo engine (the oracle), outcomes and alignment metrics.

Physics-property tests: each asserts a physical fact that a broken scene, controller or finger
geometry would violate.
"""

from __future__ import annotations

import copy
import dataclasses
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
    return config.TaskSpec()


@pytest.fixture(scope="module")
def sc(task):
    return scene.build_scene(task)


def _params(task, **changes):
    p = geometry.FingerParams.from_spec(dataclasses.replace(task.finger, **changes))
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[None], p)


def _stack(*ps):
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *ps)


def _run(sc, task, params, perts):
    perts = np.concatenate([np.zeros((1, 3), np.float32), np.asarray(perts, np.float32)])
    snaps = grasp.simulate_c(sc, task, params, perts)
    return grasp.classify(sc, task, snaps, params.stroke), snaps


@pytest.fixture(scope="module")
def v_and_flat(sc, task):
    """V-groove and flat finger (same blank, cutdepth 0) on a shared set of perturbations."""
    perts = [
        (0, 0, 5 * DEG),
        (0, 0, -5 * DEG),
        (0, 2e-3, 0),
        (0, -2e-3, 0),
        (2e-3, 1e-3, 5 * DEG),
        (0, 7e-3, 0),  # the boss lands beyond the groove mouth (half-width 4.5 mm)
        (0, 3e-3, 20 * DEG),  # both ends far outside the groove's capture range
    ]
    params = _stack(_params(task), _params(task, cut="flat"))
    flat_sc = scene.build_scene(
        dataclasses.replace(task, finger=dataclasses.replace(task.finger, cut="flat"))
    )
    out_v, _ = _run(sc, task, jax.tree_util.tree_map(lambda x: x[:1], params), perts)
    out_f, _ = _run(flat_sc, task, jax.tree_util.tree_map(lambda x: x[1:], params), perts)
    return out_v, out_f


def test_centred_grasp_aligned_with_both_fingers_in_contact(sc, task):
    """Step the centred grasp in C MuJoCo and look at the contacts at the end of the hold."""
    m = scene.apply_design_c(sc, jax.tree_util.tree_map(lambda x: x[0], _params(task)))
    d = mujoco.MjData(m)
    qpos, act, _ = grasp.start_state(
        sc, jax.tree_util.tree_map(lambda x: x[0], _params(task)), np.zeros((1, 3))
    )
    d.qpos[:], d.act[:] = qpos[0], act[0]
    ctrl = grasp.control_schedule(task)
    for u in ctrl:
        d.ctrl[:] = u
        mujoco.mj_step(m, d)
    left = set(sc.finger_geom_ids[0])
    right = set(sc.finger_geom_ids[1])
    part = {i for i in range(m.ngeom) if m.geom_bodyid[i] == sc.part_body_id}
    touching = {"left": False, "right": False}
    for c in d.contact[: d.ncon]:
        pair = {int(c.geom1), int(c.geom2)}
        if pair & part and c.dist < 0:
            touching["left"] |= bool(pair & left)
            touching["right"] |= bool(pair & right)
    assert touching == {"left": True, "right": True}
    # Lifted to the commanded height, at rest in the hand, with little interpenetration.
    a = sc.part_qpos_adr
    assert d.qpos[a + 2] > 0.9 * task.sim.lift_mm * 1e-3
    v = sc.part_dof_adr  # velocities are indexed by dof, not by qpos address
    hand_vel = d.qvel[sc.lift_dof_adr]
    assert np.abs(d.qvel[v : v + 3] - [0, 0, hand_vel]).max() < 1e-3  # < 1 mm/s: no jitter
    assert np.abs(d.qvel[v + 3 : v + 6]).max() < 0.02  # rad/s
    pen = max(-c.dist for c in d.contact[: d.ncon] if {int(c.geom1), int(c.geom2)} & part)
    assert pen < 0.5e-3
    out, _ = _run(sc, task, _params(task), np.zeros((0, 3)))
    assert int(out.status[0, 0]) == grasp.Status.SUCCESS and bool(out.aligned[0, 0])


def test_v_groove_corrects_theta_and_y_that_flat_finger_keeps(v_and_flat):
    out_v, out_f = v_and_flat
    # perturbations 1..5 (after the nominal at 0): +-5 deg, +-2 mm lateral, a combination (the
    # r = 5 mm boss is drawn in up to m - r sin(atan mu) = 4.5 - 5 sin(atan 0.4) = 2.64 mm)
    assert np.asarray(out_v.aligned[0, 1:6]).all()
    assert not np.asarray(out_f.aligned[0, 1:5]).any()
    # Flat jaws cannot push a round end sideways: a lateral error stays (within 0.3 mm). (A turned
    # part is not kept at its angle either: squeezed on its round ends it rolls on, or back, by
    # an amount that depends on the contact history, so only "not aligned" is asserted there.)
    err_f = np.asarray(out_f.error[0])
    assert np.all(np.abs(np.abs(err_f[3:5, 1]) - 2e-3) < 0.3e-3)
    # The V-groove removes it to within the tolerance.
    err_v = np.asarray(out_v.error[0])
    assert np.abs(err_v[1:6, 2]).max() < 1 * DEG
    assert np.abs(err_v[1:6, 1]).max() < 0.5e-3


def test_perturbation_beyond_capture_range_is_not_aligned(v_and_flat):
    out_v, _ = v_and_flat
    assert not np.asarray(out_v.aligned[0, 6:]).any()


def test_zero_force_does_not_hold_the_part(sc, task):
    # a task with finger.force_n = 0 is refused (test_config); a design may still reach 0 N
    zero = _params(task)._replace(force=np.zeros(1, np.float32))
    out, _ = _run(sc, task, zero, np.zeros((0, 3)))
    # the jaws stay where they started, 1 mm clear of the part: never grasped, not "dropped"
    assert int(out.status[0, 0]) == grasp.Status.NOT_LIFTED
    assert not bool(out.aligned[0, 0])


def test_c_engine_is_deterministic(sc, task):
    key = jax.random.key(3)
    p1 = np.asarray(grasp.sample_perturbations(key, task.perturb, 6))
    p2 = np.asarray(grasp.sample_perturbations(key, task.perturb, 6))
    np.testing.assert_array_equal(p1, p2)
    a = grasp.simulate_c(sc, task, _params(task), p1)
    b = grasp.simulate_c(sc, task, _params(task), p2)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_c_engine_from_two_threads_at_once_gives_the_serial_results(sc, task):
    """`simulate_c` called from two threads at once (the workflow rolls Fig. 1 out beside the
    C engine's final evaluation): mujoco.rollout's shared thread pool crashed the process
    before the calls were serialized; each call gets the rollouts it gets alone."""
    from concurrent.futures import ThreadPoolExecutor

    perts = [
        np.asarray(grasp.sample_perturbations(jax.random.key(s), task.perturb, 6)) for s in (4, 5)
    ]
    flat = _params(task, cutdepth_mm=0.0)
    alone = [grasp.simulate_c(sc, task, _params(task), perts[0])]
    alone.append(grasp.simulate_c(sc, task, flat, perts[1]))
    with ThreadPoolExecutor(2) as pool:
        runs = [
            pool.submit(grasp.simulate_c, sc, task, _params(task), perts[0], chunk=2),
            pool.submit(grasp.simulate_c, sc, task, flat, perts[1], chunk=2),
        ]
        both = [r.result() for r in runs]
    for a, b in zip(alone, both, strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)


def test_design_patched_into_c_model_rolls_out_as_if_compiled(task):
    """A design far from the nominal one (a deep, wide V set into a flat finger's scene)
    simulates exactly like the same design compiled from its MJCF. The compiler's per-body
    collision bounds (`bvh_aabb`) and same-frame flags (`geom_sameframe`) describe the nominal
    finger: left stale, the jaws close 1 mm deeper and the part turns instead of aligning."""
    changes = dict(cutdepth_mm=6.1, cutangle_deg=105.8, width_mm=28.9, depth_mm=32.4, force_n=9.3)
    params = _params(task, **changes)

    def with_finger(**c):
        return dataclasses.replace(task, finger=dataclasses.replace(task.finger, **c))

    flat = scene.build_scene(with_finger(cutdepth_mm=0.0))  # an optimization from a flat finger
    compiled = scene.build_scene(with_finger(**changes))
    perts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.5 * DEG], [0.0, 0.3e-3, -5.0 * DEG]])
    a = grasp.simulate_c(flat, task, params, perts)
    b = grasp.simulate_c(compiled, task, params, perts)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-9)
    # and that design aligns: the V turns the part back to the nominal angle
    out = grasp.classify(flat, task, a, params.stroke, nominal=0)
    assert np.asarray(out.aligned).all()


def test_sample_perturbations_bounds_and_batch_invariance(task):
    key = jax.random.key(0)
    big = np.asarray(grasp.sample_perturbations(key, task.perturb, 64))
    small = np.asarray(grasp.sample_perturbations(key, task.perturb, 8))
    np.testing.assert_array_equal(big[:8], small)
    sig = np.array([3e-3, 3e-3, 8 * DEG])
    assert np.all(np.abs(big) <= sig + 1e-7)
    assert np.all(np.abs(big).max(0) > 0.7 * sig)  # actually spans the range


def test_grid_perturbations_order_and_centre(task):
    spec = config.PerturbSpec(x_mm=(-2, 2, 3), y_mm=(-1, 1, 3), theta_deg=(-10, 10, 5))
    perts, shape = grasp.grid_perturbations(spec)
    assert shape == (3, 3, 5) and perts.shape == (45, 3)
    grid = perts.reshape(shape + (3,))
    np.testing.assert_allclose(grid[1, 1, 2], [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(grid[2, 0, 4], [2e-3, -1e-3, 10 * DEG], rtol=1e-6)


def _brute_box(g: np.ndarray) -> tuple[int, int, int]:
    """The documented box by enumeration, in exact fractions: the largest normalized volume, then
    the largest smallest normalized half-width, then the largest along dx, dy, dtheta."""
    from fractions import Fraction

    cx, cy, ct = (n // 2 for n in g.shape)
    best, arg = None, None
    for a in range(cx + 1):
        for b in range(cy + 1):
            for c in range(ct + 1):
                if g[cx - a : cx + a + 1, cy - b : cy + b + 1, ct - c : ct + c + 1].all():
                    cells = zip((a, b, c), g.shape, strict=True)
                    w = [Fraction(2 * k + 1, 2 * (n - 1)) for k, n in cells]
                    key = (w[0] * w[1] * w[2], min(w), *w)
                    if best is None or key > best:
                        best, arg = key, (a, b, c)
    return arg


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_capability_box_matches_brute_force(seed):
    spec = config.PerturbSpec(x_mm=(-2, 2, 5), y_mm=(-3, 3, 7), theta_deg=(-9, 9, 7))
    rng = np.random.default_rng(seed)
    xs, ys, ts = np.meshgrid(*(np.linspace(-1, 1, n) for n in (5, 7, 7)), indexing="ij")
    r = rng.uniform(0.5, 1.2, 3)
    g = (np.abs(xs) / r[0]) ** 2 + (np.abs(ys) / r[1]) ** 2 + (np.abs(ts) / r[2]) ** 2 < 1.0
    g &= rng.uniform(size=g.shape) > 0.05
    g[2, 3, 3] = True
    box = np.asarray(grasp.capability_box(jnp.asarray(g), spec))
    a, b, c = _brute_box(g)
    np.testing.assert_allclose(box, [a * 1e-3, b * 1e-3, c * 3 * DEG], rtol=1e-5, atol=1e-9)


def test_capability_box_empty_when_centre_fails():
    spec = config.PerturbSpec(x_mm=(-1, 1, 3), y_mm=(-1, 1, 3), theta_deg=(-1, 1, 3))
    g = np.ones((3, 3, 3), bool)
    g[1, 1, 1] = False
    assert np.all(np.asarray(grasp.capability_box(jnp.asarray(g), spec)) == 0)


def test_capability_box_tie_break_is_documented_and_ties_are_listed():
    """Three boxes of equal normalized volume, (1, 1, 1), (4, 1, 0) and (0, 1, 4) steps, and no
    larger one: the most evenly shaped wins (smallest half-width 3/16 of the range against
    1/16), then dx before dtheta; all three are listed, best first. The old argmax took the first
    in memory order, (0, 1, 4)."""
    spec = config.PerturbSpec(x_mm=(-4, 4, 9), y_mm=(-4, 4, 9), theta_deg=(-8, 8, 9))
    g = np.zeros((9, 9, 9), bool)
    g[3:6, 3:6, 3:6] = True  # (1, 1, 1)
    g[0:9, 3:6, 4] = True  # (4, 1, 0)
    g[4, 3:6, 0:9] = True  # (0, 1, 4)
    failed = g.copy()
    failed[4, 4, 4] = False
    batch = jnp.asarray(np.stack([g, failed]))
    box = np.asarray(grasp.capability_box(batch, spec))
    np.testing.assert_allclose(box[0], [1e-3, 1e-3, 2 * DEG], rtol=1e-6)
    assert np.all(box[1] == 0)
    assert _brute_box(g) == (1, 1, 1)
    widths, tied = grasp.capability_box_ties(batch, spec)
    widths, tied = np.asarray(widths), np.asarray(tied)
    assert tied.shape == (2, 5 * 5 * 5) and not tied[1].any()
    listed = widths[tied[0]] / [1e-3, 1e-3, 2 * DEG]
    np.testing.assert_allclose(listed, [[1, 1, 1], [4, 1, 0], [0, 1, 4]], atol=1e-5)
    np.testing.assert_allclose(widths[np.argmax(tied[0])], box[0])
    # under jit too (it runs inside the jitted evaluate_batch)
    np.testing.assert_array_equal(
        np.asarray(jax.jit(grasp.capability_box, static_argnums=1)(batch, spec)), box
    )


def _outcomes(status, error, aligned):
    status, error = np.asarray(status, np.int32), np.asarray(error, np.float32)
    zeros = np.zeros(status.shape, np.float32)
    return grasp.Outcomes(status, error, zeros, np.asarray(aligned, bool), error)


def test_variance_alignment_counts_every_grasp():
    """Half the grasps end aligned at one identical pose, the other half slipped to scattered
    poses (the issue's case: A was 1.00 with 49 % misaligned, all "slipped"). A is at most the
    aligned fraction; a misaligned success near the aligned pose does not raise it; A = 1 only
    when every grasp ends aligned at the same pose."""
    rng = np.random.default_rng(1)
    num = 200
    perts = (rng.uniform(-1, 1, (num, 3)) * [3e-3, 3e-3, 0.1]).astype(np.float32)
    slipped = np.arange(num) % 2 == 1
    error = np.where(slipped[:, None], perts, 0.0)
    status = np.where(slipped, grasp.Status.SLIPPED, grasp.Status.SUCCESS)
    m = grasp.alignment_metrics(_outcomes(status, error, ~slipped), perts)
    assert float(m.success_rate[()]) == pytest.approx(0.5)
    assert float(m.variance_alignment[()]) == pytest.approx(0.5, abs=1e-6)  # was 1.0
    # the slipped half turned into misaligned successes 0.6 mm off: still unaligned
    near = np.where(slipped[:, None], [6e-4, 0.0, 0.0], 0.0)
    m2 = grasp.alignment_metrics(_outcomes(np.zeros(num), near, ~slipped), perts)
    assert float(m2.variance_alignment[()]) <= float(m.variance_alignment[()]) + 1e-7
    # every grasp aligned at one pose: 1; every grasp aligned but spread: below 1
    all_ok = np.ones(num, bool)
    m3 = grasp.alignment_metrics(_outcomes(np.zeros(num), np.zeros((num, 3)), all_ok), perts)
    assert float(m3.variance_alignment[()]) == pytest.approx(1.0, abs=1e-6)
    spread = perts * 0.1
    m4 = grasp.alignment_metrics(_outcomes(np.zeros(num), spread, all_ok), perts)
    assert 0.85 < float(m4.variance_alignment[()]) < 0.95
    # an axial part's yaw spread does not count
    yaw_only = np.zeros((num, 3), np.float32)
    yaw_only[:, 2] = perts[:, 2]
    m5 = grasp.alignment_metrics(_outcomes(np.zeros(num), yaw_only, all_ok), perts)
    m6 = grasp.alignment_metrics(_outcomes(np.zeros(num), yaw_only, all_ok), perts, ignore_yaw=True)
    assert float(m5.variance_alignment[()]) == pytest.approx(0.5, abs=1e-5)
    assert float(m6.variance_alignment[()]) == pytest.approx(1.0, abs=1e-6)


def test_variance_alignment_index_closed_form():
    """A perfectly aligning gripper scores 1, one that passes the input through scores 0."""
    perts = np.random.default_rng(0).uniform(-1, 1, (400, 3)).astype(np.float32) * [3e-3, 3e-3, 0.1]
    status = np.zeros((2, 400), np.int32)
    in_hand = np.stack([np.zeros((400, 3)), perts]).astype(np.float32)
    out = grasp.Outcomes(status, in_hand, np.zeros((2, 400)), np.ones((2, 400), bool), in_hand)
    m = grasp.alignment_metrics(out, perts)
    np.testing.assert_allclose(np.asarray(m.variance_alignment), [1.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(float(m.sigma_ang_rad[1]), 2 * 0.1 / math.sqrt(12), rtol=0.1)


def test_uncentred_grid_rejected_for_capability_box():
    with pytest.raises(config.ConfigError, match="perturb.y_mm"):
        grasp.check_grid_centred(config.PerturbSpec(y_mm=(-1.0, 2.0, 5)))


def test_c_blow_ups_are_sim_failures_and_not_printed(sc, task, capfd, monkeypatch, tmp_path):
    """A rollout that blows up in C MuJoCo is a SIM_FAILURE; its C warning is neither printed
    nor appended to MUJOCO_LOG.TXT in the working directory, and the handler is restored."""
    monkeypatch.chdir(tmp_path)
    m = copy.copy(sc.model)
    m.opt.gravity[:] = (0.0, 0.0, -1e12)  # every rollout's first step: huge QACC, reset
    blowing = dataclasses.replace(sc, model=m)
    before = mujoco.get_mju_user_warning()
    out, snaps = _run(blowing, task, _params(task), np.zeros((2, 3)))
    assert (np.asarray(out.status) == grasp.Status.SIM_FAILURE).all()
    full_time = (grasp.phase_ends(task)[-1] + 1) * task.sim.timestep_s
    assert np.all(np.asarray(snaps.time_hold) < 0.5 * full_time)  # reset by C MuJoCo
    printed = capfd.readouterr()
    assert "unstable" not in printed.out + printed.err
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert mujoco.get_mju_user_warning() is before


def test_other_c_warnings_are_raised_once_per_kind():
    full = "Too many contacts. Increase arena memory allocation. (ncon = 40) Time = 0.1230."
    msgs = [
        "Nan, Inf or huge value in QACC at DOF 0. The simulation is unstable. Time = 0.5520.",
        full,
        full.replace("0.1230", "0.2000"),
    ]
    with pytest.warns(RuntimeWarning, match=r"2 time\(s\).*Too many contacts") as rec:
        assert grasp._raise_c_warnings(msgs) == 1
    assert len(rec) == 1
    assert grasp._raise_c_warnings(msgs[:1]) == 1  # a blow-up alone warns nothing


def test_c_warnings_collects_from_the_rollout_threads():
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><option gravity="0 0 -1e12"/><worldbody><body><freejoint/>'
        '<geom size=".1"/></body></worldbody></mujoco>'
    )
    from mujoco import rollout

    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    init = np.zeros((8, mujoco.mj_stateSize(m, spec)))
    with grasp.c_warnings() as outer:
        with grasp.c_warnings() as inner:
            datas = [mujoco.MjData(m) for _ in range(2)]
            rollout.rollout([m] * 8, datas, init, np.zeros((1, 3, 0)))
        assert len(inner) == 8 and all(grasp._UNSTABLE.match(s) for s in inner)
    assert outer == inner  # both open blocks collected every warning


@pytest.fixture(scope="module")
def cylinder(tmp_path_factory):
    """A 12 mm x 8 mm cylinder (64 sides) read from an STL, and C MuJoCo rollouts of the task's
    V finger on it with yaw perturbations (which nothing turns back: a round part has no yaw)."""
    path = tmp_path_factory.mktemp("cylinder") / "cylinder.stl"
    trimesh.creation.cylinder(radius=6.0, height=8.0, sections=64).export(path)
    task = config.TaskSpec(part=config.PartSpec(kind="mesh", path=str(path)))
    part = geometry.load_part(task.part)
    sc = scene.build_scene(task, part)
    perts = np.array(
        [(0, 0, 0), (0, 0, 10 * DEG), (0, 0, -10 * DEG), (0, 1e-3, 20 * DEG), (1e-3, 0, -15 * DEG)],
        np.float32,
    )
    params = _params(task)
    return task, part, sc, params, grasp.simulate_c(sc, task, params, perts)


def _with_part(task, **changes):
    return dataclasses.replace(task, part=dataclasses.replace(task.part, **changes))


def _turn_part(sc, snaps, quat, rollouts=slice(None)):
    """The snapshots with the part's orientation turned by `quat` (wxyz, world frame) from the
    close on (all three qpos snapshots, so the hold sees no slip) in the given rollouts."""
    a = sc.part_qpos_adr + 3
    out = {}
    for name in ("qpos_close", "qpos_lift", "qpos_hold"):
        q = np.array(getattr(snaps, name), np.float64)
        turned = q[..., a : a + 4].copy()
        for idx in np.ndindex(q.shape[:-1]):
            mujoco.mju_mulQuat(turned[idx], np.asarray(quat, np.float64), q[idx][a : a + 4])
        q[..., rollouts, a : a + 4] = turned[..., rollouts, :]
        out[name] = q
    return snaps._replace(**out)


def test_axial_part_ignores_yaw_but_checks_tilt(cylinder):
    task, part, sc, params, snaps = cylinder
    assert geometry.detect_symmetry(part.mesh) == ("axial", 1)
    plain = grasp.classify(sc, task, snaps, params.stroke)
    axial = grasp.classify(sc, _with_part(task, symmetry="axial"), snaps, params.stroke)
    status = np.asarray(plain.status)
    assert np.all(status == grasp.Status.SUCCESS)
    # centred in x and y within tolerance, but turned by about the input yaw: misaligned as a
    # part with a yaw, aligned as an axial one
    err = np.asarray(plain.error)[0]
    assert np.all(np.abs(err[:, :2]) < 0.5e-3)
    assert np.all(np.abs(err[1:, 2]) > 5 * DEG)
    np.testing.assert_array_equal(np.asarray(plain.aligned)[0], [True, False, False, False, False])
    assert np.all(np.asarray(axial.aligned))
    np.testing.assert_array_equal(np.asarray(axial.error)[0, :, 2], 0.0)
    # tipped by 3 deg about x at the end of the hold: the tilt is still checked (1 deg); against
    # the hand centre (nominal=None), as the nominal grasp is tipped too
    s, c = math.sin(1.5 * DEG), math.cos(1.5 * DEG)
    t_axial = _with_part(task, symmetry="axial")
    upright = grasp.classify(sc, t_axial, snaps, params.stroke, nominal=None)
    tipped = grasp.classify(sc, t_axial, _turn_part(sc, snaps, (c, s, 0, 0)), params.stroke, None)
    assert np.all(np.asarray(upright.aligned))
    assert np.all(np.asarray(tipped.status) == grasp.Status.SUCCESS)
    assert not np.any(np.asarray(tipped.aligned))  # by the tilt alone
    np.testing.assert_allclose(np.asarray(tipped.tilt_rad)[0], 3 * DEG, atol=0.5 * DEG)


@pytest.mark.parametrize(
    ("turn_deg", "symmetry", "order", "aligned"),
    [
        (60.0, "none", 1, False),
        (60.0, "n-fold", 6, True),
        (60.0, "n-fold", 4, False),
        (-90.0, "n-fold", 4, True),
        (30.0, "n-fold", 6, False),
    ],
)
def test_n_fold_part_checks_yaw_modulo_its_turn(cylinder, turn_deg, symmetry, order, aligned):
    """A copy of the centred grasp whose part is turned by `turn_deg` about the vertical after
    the hold: aligned with the centred grasp exactly when the turn is a multiple of 360/N deg."""
    task, _, sc, params, snaps = cylinder
    twice = jax.tree_util.tree_map(lambda x: np.concatenate([x[:, :1], x[:, :1]], axis=1), snaps)
    half = math.radians(turn_deg) / 2
    turned = _turn_part(sc, twice, (math.cos(half), 0, 0, math.sin(half)), slice(1, 2))
    t = _with_part(task, symmetry=symmetry, symmetry_order=order)
    out = grasp.classify(sc, t, turned, params.stroke)
    assert bool(np.asarray(out.aligned)[0, 1]) is aligned
    period = 2 * math.pi / order
    expect = math.radians(turn_deg) - period * round(math.radians(turn_deg) / period)
    assert float(np.asarray(out.error)[0, 1, 2]) == pytest.approx(expect, abs=1e-4)
    np.testing.assert_allclose(np.asarray(out.error)[0, 1, :2], 0.0, atol=1e-6)
