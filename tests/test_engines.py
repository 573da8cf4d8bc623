"""MJX engine: contract tests (one compile per spec, determinism) and agreement with C MuJoCo.

MJX on CPU is ~50-100x slower than C MuJoCo, so the CI tests here use a short schedule and tiny
batches; the >= 200-perturbation agreement test is marked slow and is run on a GPU machine
(MJXGRIP_TEST_GPU=1 MJXGRIP_SLOW=1 pytest tests/test_engines.py).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxgrip import config, geometry, grasp, scene

DEG = math.pi / 180


@pytest.fixture(scope="module")
def short_task():
    sim = config.SimSpec(close_s=0.2, lift_s=0.08, hold_s=0.02, lift_mm=6.0)
    return config.TaskSpec(sim=sim)


# The shared compile's batch: 5 designs x 2 grasps with at most 6 worlds per call run as two
# chunks of 3 designs, the second padded with a copy of the last design.
MAX_WORLDS = 6


def _compile(task, *, flat_worlds=False):
    """The jitted rollout of a design batch and a trace counter: the library's
    `simulate_designs_mjx` (chunks of whole designs, each a designs x perturbations vmap, as
    impl="jax" runs it), or with flat_worlds=True one unchunked vmap over D x P flat worlds (the
    layout MuJoCo Warp runs)."""
    from mujoco import mjx

    sc = scene.build_scene(task)
    mx = mjx.put_model(sc.model)
    traces = []

    def run(params, perts):
        traces.append(1)  # runs once per trace
        if flat_worlds:
            bm, axes = scene.apply_designs_mjx(mx, sc, params)
            return grasp.simulate_mjx(bm, axes, sc, task, perts, flat_worlds=True)
        return grasp.simulate_designs_mjx(
            mx, sc, task, params, perts, impl="jax", max_worlds=MAX_WORLDS
        )

    return sc, jax.jit(run), traces


@pytest.fixture(scope="module")
def compiled(short_task):
    return _compile(short_task)


def _designs(task, cutdepths_mm):
    ps = [
        geometry.FingerParams.from_spec(dataclasses.replace(task.finger, cutdepth_mm=c))
        for c in cutdepths_mm
    ]
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ps)


PERTS = np.array([[0, 0, 0], [0, 2e-3, 0]], np.float32)


def _determined(depths_mm, perts=PERTS):
    """(D, P) mask of the rollouts whose in-hand pose the physics determines: all but the flat
    finger's off-centre grasps. Squeezed between flat jaws, the lever's round end has no restoring
    torque (geometry.py), so its yaw there is set by rounding, and the yaw carries the part's
    position with it. Measured for the flat finger at the 2 mm offset (AMD EPYC, AVX2): MJX's
    designs x perturbations vmap of 4 designs 0.88 deg with 2 grasps per design and 0.53 deg with
    4, the flat-world layout -0.03 and 0.54 deg, C MuJoCo 0.001 deg; what is determined there is
    that the part is held and stays off centre."""
    flat = np.asarray(depths_mm) == 0.0
    off_centre = np.any(np.asarray(perts) != 0.0, axis=-1)
    return ~(flat[:, None] & off_centre[None, :])


def test_design_batches_one_compile_and_deterministic(short_task, compiled):
    sc, fn, traces = compiled
    assert grasp.designs_per_call(5, len(PERTS), MAX_WORLDS) == 3  # two chunks, one padded
    a = _designs(short_task, [4.5, 3.0, 0.0, 2.0, 5.0])
    b = _designs(short_task, [4.0, 1.0, 2.5, 3.5, 0.0])
    out_a = jax.block_until_ready(fn(a, PERTS))
    out_b = fn(b, PERTS)
    out_a2 = fn(a, PERTS)
    assert len(traces) == 1  # a new batch of 5 designs reuses the compiled rollout
    for x, y in zip(out_a, out_a2, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert np.asarray(out_a.qpos_hold).shape == (5, 2, sc.model.nq)
    assert np.all(np.isfinite(np.asarray(out_a.qpos_hold)))
    # Designs differ in their physics: the lateral offset is corrected by deep grooves only.
    a_ = sc.part_qpos_adr + 1
    y_final = np.asarray(out_a.qpos_hold)[:, 1, a_]
    assert abs(y_final[0]) < 0.5e-3 and abs(y_final[2]) > 1.5e-3
    assert not np.array_equal(np.asarray(out_a.qpos_hold), np.asarray(out_b.qpos_hold))


def _held(o):
    """Held = success or still settling: a 20 ms hold is too short to tell a slip from settling,
    so exact classes are not compared on the short schedule (the slow grid test compares
    aligned flags over a full schedule)."""
    held = [grasp.Status.SUCCESS, grasp.Status.SLIPPED, grasp.Status.UNSETTLED]
    return np.isin(np.asarray(o.status), held)


# Well-posed designs (the boss seats on the groove walls, or the finger is flat); a 2-3 mm groove
# leaves the R5 boss balanced on the mouth edges, where the two engines' different box-mesh
# collision codes legitimately part ways. A deep groove centres the 2 mm offset and the flat finger
# keeps it, and the two kinds alternate across the chunks (designs 0-2 | 3-4 and the padding), so
# a design paired with another design's rollouts shows.
WELL_POSED_MM = [4.5, 4.0, 0.0, 5.0, 0.0]


def _assert_same_grasps(a, b, *, xy_m, theta):
    """Two classified rollouts of WELL_POSED_MM x PERTS: the part held in all of them, the same
    in-hand poses within (xy_m, theta) where the physics sets them (`_determined`), and in both
    the designs differ at the 2 mm offset (deep grooves centre it, the flat finger keeps it)."""
    held = _held(a)
    np.testing.assert_array_equal(held, _held(b))
    assert held.all()
    err = np.abs(np.asarray(a.in_hand) - np.asarray(b.in_hand))[_determined(WELL_POSED_MM)]
    assert err[:, :2].max() < xy_m and err[:, 2].max() < theta
    deep = np.asarray(WELL_POSED_MM) > 0.0
    for o in (a, b):
        y = np.abs(np.asarray(o.in_hand)[:, 1, 1])  # in-hand y at the 2 mm offset (PERTS[1])
        assert np.all(y[deep] < 0.5e-3) and np.all(y[~deep] > 1.5e-3)


def test_mjx_matches_c_on_short_schedule(short_task, compiled):
    sc, fn, _ = compiled
    params = _designs(short_task, WELL_POSED_MM)
    m = fn(params, PERTS)
    c = grasp.simulate_c(sc, short_task, jax.tree_util.tree_map(np.asarray, params), PERTS)
    om = grasp.classify(sc, short_task, m, params.stroke)
    oc = grasp.classify(sc, short_task, c, np.asarray(params.stroke))
    # Both engines lift the part in the same rollouts, to the same in-hand pose within the
    # alignment tolerances' scale.
    _assert_same_grasps(om, oc, xy_m=0.3e-3, theta=1 * DEG)


def test_flatten_worlds_pairs_each_world_with_its_design(short_task):
    from mujoco import mjx

    sc = scene.build_scene(short_task)
    params = _designs(short_task, [4.5, 3.0, 0.0])
    bm, axes = scene.apply_designs_mjx(mjx.put_model(sc.model), sc, params)
    perts = jnp.arange(3 * 5 * 3, dtype=jnp.float32).reshape(3, 5, 3)
    fm, flat, shape = grasp.flatten_worlds(bm, axes, perts)
    assert shape == (3, 5) and flat.shape == (15, 3)
    for w in range(15):
        d, p = divmod(w, 5)
        np.testing.assert_array_equal(np.asarray(fm.geom_size[w]), np.asarray(bm.geom_size[d]))
        np.testing.assert_array_equal(np.asarray(flat[w]), np.asarray(perts[d, p]))
    # shared perturbations (P, 3) repeat for every design
    _, flat2, _ = grasp.flatten_worlds(bm, axes, perts[0])
    np.testing.assert_array_equal(np.asarray(flat2[10:]), np.asarray(perts[0]))
    with pytest.raises(ValueError, match="2 designs, the model has 3"):
        grasp.flatten_worlds(bm, axes, perts[:2])


def test_designs_per_call_chunks_whole_designs():
    assert grasp.designs_per_call(32, 1024, 0) == 32  # no limit
    assert grasp.designs_per_call(32, 1024, 32768) == 32  # fits
    assert grasp.designs_per_call(32, 1024, 16384) == 16  # the default: two calls
    assert grasp.designs_per_call(64, 1024, 32768) == 32
    assert grasp.designs_per_call(5, 1024, 3000) == 2  # 3 calls of 2, 2, 1 (+1 padded)
    # the fewest calls, evenly filled: 20 designs at <= 16 per call run as 2 x 10, not 16 + 4
    assert grasp.designs_per_call(20, 1024, 16384) == 10
    assert grasp.designs_per_call(33, 1024, 16384) == 11
    assert grasp.designs_per_call(4, 70000, 32768) == 1  # one design always runs whole
    for d in range(1, 70):
        for fit in range(1, 20):
            per = grasp.designs_per_call(d, 1000, fit * 1000)
            calls = -(-d // per)
            assert per <= fit and calls == -(-d // min(fit, d))  # within the cap, fewest calls
            assert calls * per - d < calls  # padding below one design per call


def test_flat_worlds_equal_chunked_designs_x_perturbations(short_task, compiled):
    """Two layouts of the same rollouts: one vmap over D x P flat worlds in one call (what MuJoCo
    Warp runs) and `simulate_designs_mjx`'s sequential chunks of whole designs, each a designs x
    perturbations vmap (`engine.max_worlds`; the last chunk padded). Each world runs its own
    design, and each design gets its own rollouts, in order."""
    sc, fn, _ = compiled
    _, flat_fn, _ = _compile(short_task, flat_worlds=True)
    params = _designs(short_task, WELL_POSED_MM)
    chunked, flat = fn(params, PERTS), flat_fn(params, PERTS)
    for x, y in zip(chunked, flat, strict=True):
        assert np.asarray(y).shape == np.asarray(x).shape
    oc, of = (grasp.classify(sc, short_task, s, params.stroke) for s in (chunked, flat))
    assert np.asarray(oc.status).shape == (5, 2)
    # The layouts order the float operations differently: the same in-hand poses, not bit-equal
    # states. With creeping contacts (impratio 1) they agreed to 0.1 mm; with sticking
    # (Coulomb) contacts a rounding difference can stop the part a little elsewhere while it is
    # still settling at the end of this 20 ms hold: 0.11 mm at the centred grasp of the 4.5 mm
    # groove, 0.20 deg in yaw (2-core AMD EPYC). Bounded at half the alignment tolerances, the
    # scale at which two layouts would tell a different outcome.
    _assert_same_grasps(of, oc, xy_m=0.25e-3, theta=0.5 * DEG)


def _warp_ready() -> bool:
    import importlib.util

    return importlib.util.find_spec("warp") is not None  # Warp also runs on the CPU (LLVM)


@pytest.mark.skipif(not _warp_ready(), reason="needs warp-lang")
def test_warp_rollouts_keep_few_graphs_and_flag_buffer_overflows(short_task):
    """Each of an MJX-Warp rollout's FFI calls keeps at most WARP_GRAPH_CACHE CUDA graphs
    (each holds its step's scratch memory; Warp's default of 32 ran a GPU out of memory), the
    rollouts hold the part, and rollouts that overflowed Warp's buffers are failures."""
    from mujoco.mjx.warp import ffi

    sc = scene.build_scene(short_task)
    mx = grasp.put_model(sc.model, "warp")
    params = _designs(short_task, [short_task.finger.cutdepth_mm, 0.0])
    bm, axes = scene.apply_designs_mjx(mx, sc, params)
    d0 = grasp.make_template_data(sc.model, "warp", 2 * len(PERTS))
    fn = jax.jit(lambda m, p: grasp.simulate_mjx(m, axes, sc, short_task, p, data=d0))
    snaps = jax.block_until_ready(fn(bm, jnp.asarray(PERTS)))
    calls = list(ffi._JAX_CALLABLE_VARIADIC_TUPLE_REGISTRY.values())
    assert calls and all(c.graph_cache_max <= grasp.WARP_GRAPH_CACHE for c in calls)
    out = grasp.classify(sc, short_task, snaps, params.stroke)
    held = np.isin(np.asarray(out.status), [grasp.Status.SUCCESS, grasp.Status.SLIPPED])
    assert held.all()

    # Too few constraint rows: MuJoCo Warp drops rows (and prints so). With 30 rows these
    # rollouts would still "hold" the part (measured); they must come out as simulation
    # failures instead.
    from mujoco import mjx

    small = mjx.make_data(sc.model, impl="warp", naconmax=32 * 2 * len(PERTS), njmax=30)
    fn_small = jax.jit(lambda m, p: grasp.simulate_mjx(m, axes, sc, short_task, p, data=small))
    out_small = grasp.classify(sc, short_task, fn_small(bm, jnp.asarray(PERTS)), params.stroke)
    assert (np.asarray(out_small.status) == grasp.Status.SIM_FAILURE).all()


@pytest.mark.slow
@pytest.mark.parametrize(
    "impl",
    [
        "jax",
        pytest.param(
            "warp",
            marks=pytest.mark.skipif(not _warp_ready(), reason="needs warp-lang"),
        ),
    ],
)
def test_engines_agree_on_aligned_flags_over_a_grid(impl):
    """>= 200 perturbations x 2 designs (V-groove and flat): >= 95% identical aligned flags."""
    task = config.TaskSpec(
        perturb=config.PerturbSpec(x_mm=(-2, 2, 3), y_mm=(-4, 4, 9), theta_deg=(-16, 16, 9))
    )
    sc = scene.build_scene(task)
    perts, shape = grasp.grid_perturbations(task.perturb)
    centre = int(np.ravel_multi_index(tuple(n // 2 for n in shape), shape))
    params = _designs(task, [task.finger.cutdepth_mm, 0.0])
    mx = grasp.put_model(sc.model, impl)
    bm, axes = scene.apply_designs_mjx(mx, sc, params)
    d0 = grasp.make_template_data(sc.model, impl, 2 * perts.shape[0])
    m = jax.jit(lambda mm, p: grasp.simulate_mjx(mm, axes, sc, task, p, data=d0))(
        bm, jnp.asarray(perts)
    )
    c = grasp.simulate_c(sc, task, jax.tree_util.tree_map(np.asarray, params), perts)
    om = grasp.classify(sc, task, m, params.stroke, nominal=centre)
    oc = grasp.classify(sc, task, c, np.asarray(params.stroke), nominal=centre)
    agree = (np.asarray(om.aligned) == np.asarray(oc.aligned)).mean(-1)
    print(
        "aligned-flag agreement per design:",
        agree,
        "aligned rate mjx/c:",
        np.asarray(om.aligned).mean(-1),
        np.asarray(oc.aligned).mean(-1),
    )
    assert perts.shape[0] >= 200
    assert np.all(agree >= 0.95)
    # and the physics is non-trivial: the V aligns much more than the flat finger
    assert np.asarray(oc.aligned)[0].mean() > np.asarray(oc.aligned)[1].mean() + 0.2
