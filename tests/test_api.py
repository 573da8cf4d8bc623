"""evaluate_batch contract tests and the `mjxgrip run` workflow on the smoke task (CPU, C)."""

from __future__ import annotations

import dataclasses
import gc
import importlib.util
import json
import math
import subprocess
import sys
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxgrip import align, api, config, optimize, pipeline, schedule, vision, workflow

DEG = math.pi / 180


@pytest.fixture(scope="module")
def task():
    return config.load_task("smoke")


@pytest.fixture(scope="module")
def ctx(task):
    return api.task_context(task)


@pytest.fixture(scope="module")
def traced():
    return []


@pytest.fixture(scope="module")
def evaluate(task, traced):
    def fn(key, design):
        traced.append(1)
        return api.evaluate_batch(key, design, task=task)

    return jax.jit(fn)


def _designs(task, cutdepths_mm, steps_deg):
    ds = []
    for c, s in zip(cutdepths_mm, steps_deg, strict=True):
        t = dataclasses.replace(
            task,
            finger=dataclasses.replace(task.finger, cutdepth_mm=c),
            vision=dataclasses.replace(task.vision, theta_step_deg=s),
        )
        ds.append(api.initial_design(t))
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *ds)


def test_evaluate_batch_shapes_finite_and_one_trace(task, ctx, evaluate, traced):
    d = _designs(task, [4.5, 0.0, 3.0, 4.0], [2.0, 20.0, 5.0, 10.0])
    m = evaluate(jax.random.key(0), d)
    m2 = evaluate(jax.random.key(1), _designs(task, [4.0, 1.0, 2.0, 4.5], [3.0, 4.0, 6.0, 8.0]))
    assert len(traced) == 1  # new designs and a new key: no retrace
    for name, v in m._asdict().items():
        v = np.asarray(v)
        assert v.shape[0] == 4, name
        assert np.all(np.isfinite(v)), name
    assert np.asarray(m.capability_box).shape == (4, 3)
    assert not np.array_equal(np.asarray(m.objective), np.asarray(m2.objective))
    # Physics and vision facts the metrics must show:
    # a deep V-groove aligns better than a flat finger over the grid,
    assert float(m.alignment_rate[0]) > float(m.alignment_rate[1]) + 0.2
    # finer quantization: more templates, higher predicted runtime, smaller angle error std.
    nt, rt, sd = (np.asarray(x) for x in (m.num_templates, m.runtime_s, m.vision_angle_std_rad))
    assert nt[0] > nt[2] > nt[3] > nt[1]
    assert rt[0] > rt[2] > rt[3] > rt[1]
    assert sd[0] < sd[1]
    assert np.all((np.asarray(m.compensation_rate) >= 0) & (np.asarray(m.compensation_rate) <= 1))
    # simulation failures are counted, and the task's own V finger hardly has any
    fail = np.asarray(m.sim_failure_rate)
    assert np.all((fail >= 0) & (fail <= 1)) and fail[0] < 0.02


def test_explicit_context_gives_the_compatibility_path_bits(task, ctx):
    """`evaluate_batch(key, design, ctx)` (the context from `prepare`) and the compatibility
    form `evaluate_batch(key, design, task=task)` give the same bits for the same key."""
    d = _designs(task, [0.0, 3.0], [2.0, 6.0])
    key, own = jax.random.key(3), api.prepare(task)  # host work, outside any trace
    explicit = jax.jit(lambda k, x: api.evaluate_batch(k, x, own))(key, d)
    compat = jax.jit(lambda k, x: api.evaluate_batch(k, x, task=task))(key, d)
    for a, b in zip(jax.tree.leaves(explicit), jax.tree.leaves(compat), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(TypeError, match="not both"):
        api.evaluate_batch(key, d, ctx, task=task)


def test_first_evaluation_of_a_task_inside_jit(task, ctx):
    """The per-task preparation may first happen while tracing (as in the README example)."""
    t = dataclasses.replace(task, align=dataclasses.replace(task.align, tol_x_mm=0.6))
    m = jax.jit(lambda k, d: api.evaluate_batch(k, d, task=t))(
        jax.random.key(0), api.initial_design(t)
    )
    assert np.isfinite(np.asarray(m.objective)).all()


def test_evaluate_batch_deterministic_and_common_random_numbers(task, evaluate):
    d = _designs(task, [4.5, 4.5], [5.0, 5.0])
    a = evaluate(jax.random.key(7), d)
    b = evaluate(jax.random.key(7), d)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # two identical designs in one batch see the same draws: identical metrics
    np.testing.assert_array_equal(
        np.asarray(a.compensation_rate)[0], np.asarray(a.compensation_rate)[1]
    )


def test_evaluate_batch_under_vmap_and_scan(task):
    d = _designs(task, [4.5, 0.0], [5.0, 20.0])
    keys = jax.random.split(jax.random.key(3), 2)
    f = lambda k, dd: api.evaluate_batch(k, dd, task=task)  # noqa: E731
    stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), d)
    vm = jax.jit(jax.vmap(f))(keys, stacked)
    assert np.asarray(vm.objective).shape == (2, 2)

    def body(c, k):
        return c, f(k, d).objective

    _, sc = jax.jit(lambda ks: jax.lax.scan(body, 0, ks))(keys)
    np.testing.assert_allclose(np.asarray(sc), np.asarray(vm.objective), rtol=1e-6)


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("cutdepth", float("nan"), "cutdepth"),
        ("tcpoffset", 0.5, "tcpoffset"),
        ("force", -1.0, "force"),
    ],
)
def test_bad_designs_raise_naming_the_field(task, field, value, match):
    d = api.initial_design(task)
    bad = d._replace(finger=d.finger._replace(**{field: jnp.full((1,), value, jnp.float32)}))
    with pytest.raises(ValueError, match=match):
        api.check_design(bad, task)


def test_bad_design_shapes_and_steps(task):
    d = api.initial_design(task)
    with pytest.raises(ValueError, match="theta_step_rad"):
        api.check_design(d._replace(vision=api.VisionParams(jnp.full((1,), 1.5))), task)
    with pytest.raises(ValueError, match="shape"):
        api.check_design(d._replace(vision=api.VisionParams(jnp.full((2,), 0.1))), task)
    with pytest.raises(TypeError, match="Design"):
        api.check_design({"finger": d.finger}, task)


def test_unit_design_roundtrip(task):
    d = api.initial_design(task)
    u = workflow.design_to_unit(d, task)
    d2 = workflow.unit_to_design(jnp.asarray(u)[None], task)
    for a, b in zip(jax.tree_util.tree_leaves(d), jax.tree_util.tree_leaves(d2), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)


_RANGES = [[1, 8], [60, 120], [10, 30], [6, 20], [10, 40]]  # mm, deg, mm, mm, N


def test_search_ranges_bound_every_candidate_and_keep_the_initial_design(task):
    t = dataclasses.replace(
        task, optimize=dataclasses.replace(task.optimize, finger_ranges=tuple(map(tuple, _RANGES)))
    )
    unit = jax.random.uniform(jax.random.key(0), (256, 6))
    to_design = jax.jit(lambda u: workflow.unit_to_design(u, t))  # as in the generation step
    f = to_design(jnp.concatenate([unit, jnp.zeros((1, 6)), jnp.ones((1, 6))]))
    scale = {"cutdepth": 1e3, "cutangle": 180 / np.pi, "depth": 1e3, "width": 1e3, "force": 1.0}
    for name, (lo, hi) in zip(t.optimize.finger_params, _RANGES, strict=True):
        v = np.asarray(getattr(f.finger, name)) * scale[name]
        assert np.all((v >= lo - 1e-4) & (v <= hi + 1e-4)), name
        np.testing.assert_allclose(v[-2:], [lo, hi], rtol=1e-5)  # unit 0 and 1: the range ends
    # the task's finger maps into the narrower box and back unchanged
    d = api.initial_design(t)
    d2 = workflow.unit_to_design(jnp.asarray(workflow.design_to_unit(d, t))[None], t)
    for a, b in zip(jax.tree_util.tree_leaves(d), jax.tree_util.tree_leaves(d2), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize(
    "ranges, match",
    [
        ([[1, 8]], r"finger_ranges has 1 entries: give one \[lo, hi\] per"),
        ([*_RANGES[:4], [40, 10]], r"finger_ranges\[4\] = \[40.0, 10.0\] \(for force\) .*lo < hi"),
        ([*_RANGES[:4], [10, 300]], r"finger_ranges\[4\] = \[10, 300\] for force_n .*\[0, 200\] N"),
        ([*_RANGES[:4], [30, 60]], r"finger.force_n = 20 is outside .*finger_ranges\[4\]"),
    ],
)
def test_bad_search_ranges_name_the_field(ranges, match, tmp_path):
    with pytest.raises(config.ConfigError, match=match):
        t = config.load_task(None, [f"optimize.finger_ranges={ranges}"])
        pipeline.run(t, tmp_path, progress=False)  # refused before the task's preparation
    assert not any(tmp_path.iterdir())


def test_gc_deferred_freezes_and_restores_only_its_own():
    """Collection off in the block, on (with the heap frozen) after `started()`, and the
    caller's own settings (collection off, objects frozen) left as they were."""
    assert gc.isenabled() and gc.get_freeze_count() == 0
    with schedule.gc_deferred() as started:
        assert not gc.isenabled()
        started()
        assert gc.isenabled() and gc.get_freeze_count() > 0
        started()  # once only
    assert gc.isenabled() and gc.get_freeze_count() == 0
    gc.disable()
    gc.freeze()
    frozen = gc.get_freeze_count()  # it falls as frozen objects are freed
    try:
        with schedule.gc_deferred() as started:
            started()
            assert not gc.isenabled() and 0 < gc.get_freeze_count() <= frozen
        assert not gc.isenabled() and 0 < gc.get_freeze_count() <= frozen
    finally:
        gc.unfreeze()
        gc.enable()


def test_workflow_flat_coarse_design_cannot_compensate_and_is_improved(task, tmp_path, monkeypatch):
    """Flat finger + 20 deg quantization: reported as unable to compensate; CMA-ES improves it."""
    t = dataclasses.replace(
        task,
        finger=dataclasses.replace(task.finger, cutdepth_mm=0.0),
        vision=dataclasses.replace(task.vision, theta_step_deg=20.0),
        optimize=dataclasses.replace(task.optimize, num_generations=3, population=6),
    )
    # The figure threads get host data only and make no implicit transfer: on a GPU a program
    # they ran would share the stream of the main thread's MuJoCo Warp calls (schedule.figure_job)
    jobs, figure_job = [], schedule.figure_job

    def host_only_job(seconds, name, fn, *args):
        assert not any(isinstance(x, jax.Array) for x in jax.tree.leaves(args)), name
        jobs.append((name, threading.current_thread().name))
        with jax.transfer_guard("disallow"):
            return figure_job(seconds, name, fn, *args)

    monkeypatch.setattr(schedule, "figure_job", host_only_job)
    # garbage collection is deferred from the start to the first generation's end
    gc_on, prepare = [], api.prepare

    def recorded_context(*a, **k):
        gc_on.append(("context", gc.isenabled()))
        return prepare(*a, **k)

    monkeypatch.setattr(api, "prepare", recorded_context)
    rep = pipeline.run(
        t, tmp_path, progress=False, on_generation=lambda g, r: gc_on.append((g, gc.isenabled()))
    )
    first = [g for g, _ in gc_on].index(0)
    assert first > 0 and not any(on for _, on in gc_on[:first]), gc_on
    assert [g for g, on in gc_on[first:] if on and g != "context"] == [0, 1, 2], gc_on
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert sorted(n for n, _ in jobs) == ["fig1", "fig3", "fig3_plot"], jobs
    assert all(th.startswith("mjxgrip-figures") for _, th in jobs), jobs
    assert rep["decision"]["can_compensate_initially"] is False
    assert rep["decision"]["optimized"] is True
    opt = json.loads((tmp_path / "optimization.json").read_text())
    assert opt["best"]["fitness"] < opt["initial"]["fitness"]
    assert (
        rep["final"]["metrics"]["compensation_rate"]
        > rep["initial"]["metrics"]["compensation_rate"]
    )
    for f in (
        "report.json",
        "summary.txt",
        "finger_optimized_mm.stl",
        "finger.png",
        "final_design.toml",
        "fig1_overlay.png",
        "fig3_quantization.png",
        "convergence.png",
        "checkpoint.npz",
    ):
        assert (tmp_path / f).stat().st_size > 0, f
    assert "can compensate: NO" in (tmp_path / "summary.txt").read_text()
    # the design travels: final_design.toml loads as the run's task with the final design
    final = config.load_task(tmp_path / "final_design.toml")
    want = {k: v for k, v in rep["final"]["design"].items() if k != "theta_step_deg"}
    assert dataclasses.asdict(final.finger) == {**dataclasses.asdict(t.finger), **want}
    assert final.vision.theta_step_deg == rep["final"]["design"]["theta_step_deg"]
    assert (final.perturb, final.sim) == (t.perturb, t.sim)
    # and so do its pictures: the chosen design's nominal grasp (and the others that exist)
    pics = rep["design_files"]["pictures"]
    assert "skipped" not in pics and pics["nominal"]["outcome"] in ("aligned", "misaligned")
    for info in pics.values():
        assert (tmp_path / info["png"]).stat().st_size > 0
    assert (tmp_path / "grasp_nominal.gif").stat().st_size > 0
    # the optimization's simulation failures are accounted for
    sf = rep["sim_failures"]
    assert sf["rollouts"] == 3 * 6 * workflow.num_grasps(t)
    assert 0 <= sf["rollouts_failed"] <= sf["rollouts"]
    assert sf["initial_rate"] == rep["initial"]["metrics"]["sim_failure_rate"]
    # the final design was re-selected on fresh draws, and its answer pools them with gen 0's
    sel, n_comp = rep["final"]["reselection"], t.align.num_compensation_grasps
    assert 2 <= sel["candidates"] <= 6 and sel["draws"] == t.optimize.reselect_draws
    assert rep["final"]["compensation_grasps_pooled"] == (sel["draws"] + 1) * n_comp
    pooled = (
        sel["compensation_rate"] * sel["draws"] + rep["final"]["metrics"]["compensation_rate"]
    ) / (sel["draws"] + 1)
    assert rep["final"]["compensation_rate_pooled"] == pytest.approx(pooled, abs=1e-9)
    assert rep["decision"]["can_compensate_final"] == (
        rep["final"]["compensation_rate_pooled"] >= t.align.target_rate
    )
    # the initial metrics are the optimizer's initial evaluation (same key, same design)
    assert rep["initial"]["metrics"]["compensation_rate"] == pytest.approx(
        opt["initial"]["aux"]["compensation_rate"], abs=1e-7
    )
    # Fig. 3's rows (computed in a thread during the re-selection) are the vision table's, at
    # rising rotation steps with falling template counts
    rows = rep["fig3_quantization"]
    assert len(rows) == 12 and all(r["runtime_ms"] > 0 for r in rows)
    assert np.all(np.diff([r["num_templates"] for r in rows]) <= 0)
    assert {"figures_fig1", "figures_fig3", "figures_plots"} <= set(rep["timing_s"])
    # Fig. 1 plots the final evaluation's own vision draws (same engine here: the same rate)
    assert rep["fig1"]["compensation_rate_plotted"] == pytest.approx(
        rep["final"]["metrics"]["compensation_rate"], abs=1e-6
    )
    # resume of a finished run re-evaluates nothing and reports the same result, also in a new
    # process (nothing in memory) whose own runtime measurement would give another line: it
    # continues with the run folder's vision state
    assert (tmp_path / "vision_state.npz").stat().st_size > 0
    # (nothing is held in memory between runs: each run prepares its own context)
    other = vision.RuntimeModel(jnp.float32(1.0), jnp.float32(1.0), "another measurement")
    monkeypatch.setattr(api, "_runtime_model", lambda _task, **_: other)
    rep2 = pipeline.run(t, tmp_path, progress=False, resume=True)
    assert rep2["vision_state"]["source"] == "run folder"
    assert rep2["vision_state"]["runtime_model"] == rep["vision_state"]["runtime_model"]
    assert rep2["final"]["design"] == rep["final"]["design"]
    assert rep2["final"]["metrics"] == rep["final"]["metrics"]


# The child of the test below: the smoke task's whole workflow (C engine, one generation, the
# re-selection), recording every XLA compile for the default device on the main thread.
_MAIN_THREAD_COMPILES = r"""
import json, sys, threading
import jax
from jax import monitoring
from mjxgrip import config, pipeline

seen = []

def on_compile(event, duration, fun_name="", **_):
    # host work runs under jax.default_device(cpu) (parallel.host_jit): not counted
    if (
        event == "/jax/core/compile/backend_compile_duration"
        and threading.current_thread() is threading.main_thread()
        and jax.config.jax_default_device is None
    ):
        seen.append(fun_name)

monitoring.register_event_duration_secs_listener(on_compile)
task = config.load_task("smoke", ["optimize.num_generations=1"])
rep = pipeline.run(task, sys.argv[1], progress=False, preset_given=True, optimize_always=True)
print("RESULT " + json.dumps({
    "compiles": seen,
    "optimized": rep["decision"]["optimized"],
    "reselected": rep["final"]["reselection"] is not None,
}))
"""


def test_workflow_compiles_nothing_for_the_device_on_its_main_thread(tmp_path):
    """`mjxgrip run` compiles its device programs ahead, in its pool threads, and runs no eager
    jnp operation on the device from its main thread: on a GPU each such operation is a
    program compiled on its own (tens of ms each; until 2026-12-22 there were 29, all but one
    before the first generation). A fresh process, since a compiled operation is cached for
    the rest of the process."""
    proc = subprocess.run(
        [sys.executable, "-c", _MAIN_THREAD_COMPILES, str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    r = json.loads(line[len("RESULT ") :])
    assert r["optimized"] and r["reselected"]
    assert r["compiles"] == [], r["compiles"]


def test_compensation_draws_equal_evaluate_batch_per_key(task, evaluate):
    """The re-selection's batch of draws without the grid gives, per key, the compensation rate
    that evaluate_batch gives for that key: the same grasps, the same reference grasp."""
    d = _designs(task, [4.5, 0.0, 3.0, 4.0], [2.0, 20.0, 5.0, 10.0])
    keys = jax.random.split(jax.random.key(5), 3)
    out = jax.jit(lambda k, x: api.compensation_draws(k, x, task=task))(keys, d)
    assert out["compensation_rate"].shape == (4, 3)
    for i, k in enumerate(keys):
        m = evaluate(k, d)
        np.testing.assert_array_equal(
            np.asarray(out["compensation_rate"][:, i]), np.asarray(m.compensation_rate)
        )
        np.testing.assert_array_equal(np.asarray(out["runtime_s"]), np.asarray(m.runtime_s))
        np.testing.assert_array_equal(np.asarray(out["sane"]), np.asarray(m.sane))
    # the draws differ and the designs differ (a test that can fail)
    rates = np.asarray(out["compensation_rate"])
    assert len({tuple(r) for r in rates.T}) > 1 or len(set(rates[:, 0])) > 1


def test_reselection_drops_the_lucky_best_so_far(task):
    """The optimizer's best-so-far was lucky on its draw (true rate below the target); fresh
    draws pick the cheapest candidate whose true rate meets it, never the initial design."""
    t = dataclasses.replace(
        task, optimize=dataclasses.replace(task.optimize, population=4, reselect_draws=40)
    )
    target = t.align.target_rate
    # unit[0] labels the candidate: true rate and runtime per label; x0 (label 0) is far off
    true = {0.0: target - 0.2, 0.1: target - 0.01, 0.2: target + 0.005, 0.3: target + 0.005}
    runtime = {0.0: 0.01, 0.1: 0.02, 0.2: 0.05, 0.3: 0.08}
    seen_keys = []

    def evaluate_unit(key, unit):
        seen_keys.append(np.asarray(jax.random.key_data(key)).tobytes())
        labels = [round(float(u), 1) for u in np.asarray(unit)[:, 0]]
        noise = np.asarray(jax.random.normal(key, (len(labels),))) * 0.01
        rate = np.clip([true[lb] for lb in labels] + noise, 0.0, 1.0)
        aux = {
            "compensation_rate": jnp.asarray(rate, jnp.float32),
            "runtime_s": jnp.asarray([runtime[lb] for lb in labels], jnp.float32),
            "stress_index": jnp.ones(len(labels), jnp.float32),
            "sane": jnp.ones(len(labels), jnp.float32),
        }
        return jnp.zeros(len(labels)), aux

    def record(gen, labels, fitness):
        unit = np.zeros((len(labels), 2), np.float32)
        unit[:, 0] = labels
        return optimize.GenerationRecord(
            generation=np.int32(gen),
            unit_params=unit,
            fitness=np.asarray(fitness, np.float32),
            aux={},
            best_fitness=np.float32(min(fitness)),
            best_unit=unit[int(np.argmin(fitness))],
            mean_unit=unit[0],
            sigma=np.float32(0.1),
        )

    # label 0.1 has the best fitness (a lucky draw); 0.3 appears twice (counted once)
    history = [record(0, [0.3, 0.2, 0.3, 0.1], [0.8, 0.5, 0.8, 0.2])]
    x0 = np.zeros(2, np.float32)
    out = workflow.reselect(t, workflow.draws_from_evaluate(evaluate_unit), history, x0)
    assert out["candidates"] == 4  # x0 and the three distinct candidates
    assert out["generation"] == 0 and out["fitness"] == pytest.approx(0.5)
    assert out["compensation_rate"] == pytest.approx(true[0.2], abs=0.005)
    assert out["compensation_rate"] >= target
    np.testing.assert_allclose(out["unit"], [0.2, 0.0])
    assert out["draws"] == 40 and out["grasps"] == 40 * t.align.num_compensation_grasps
    # the draws are fresh: no generation's evaluation key among them
    gen_keys = {
        np.asarray(jax.random.key_data(optimize.generation_keys(jax.random.key(0), g)[1])).tobytes()
        for g in range(100)
    }
    assert len(set(seen_keys)) == 40 and not gen_keys & set(seen_keys)
    off = dataclasses.replace(t, optimize=dataclasses.replace(t.optimize, reselect_draws=0))
    assert workflow.reselect(off, workflow.draws_from_evaluate(evaluate_unit), history, x0) is None
    # fewer candidates: the best by fitness (the lucky 0.1) and x0, in a batch of that size,
    # padded to the evaluation's population where it needs one (the multi-device path)
    two = dataclasses.replace(t, optimize=dataclasses.replace(t.optimize, reselect_candidates=2))
    assert workflow.reselect_size(two) == 2 and workflow.reselect_size(t) == 4  # <= population
    shapes = []

    def evaluate_pop(key, unit):
        shapes.append(np.shape(unit))
        return evaluate_unit(key, unit)

    small = workflow.reselect(two, workflow.draws_from_evaluate(evaluate_pop, batch=4), history, x0)
    assert small["candidates"] == 2 and small["generation"] == 0
    np.testing.assert_allclose(small["unit"], [0.1, 0.0])  # the lucky one beats x0's rate
    assert small["compensation_rate"] == pytest.approx(true[0.1], abs=0.005)
    assert set(shapes) == {(4, 2)} and len(shapes) == 40


def test_engine_impl_resolution_on_cpu():
    cpu = config.TaskSpec()
    assert api.resolve_impl(cpu) == "jax"  # auto: Warp needs a CUDA GPU
    assert api.engine_label(cpu) == "c-mujoco"
    mjx_task = config.load_task(None, ["engine.engine=mjx", "engine.impl=warp"])
    if importlib.util.find_spec("warp") is None:
        with pytest.raises(config.ConfigError, match=r'engine.impl = "warp" needs warp-lang'):
            api.resolve_impl(mjx_task)
    else:  # Warp's CPU backend runs an explicit "warp"
        assert api.resolve_impl(mjx_task) == "warp"
    assert api.engine_label(config.load_task(None, ["engine.engine=mjx"])) == "mjx-jax"
    with pytest.raises(config.ConfigError, match=r"engine.impl = 'cuda' is not allowed"):
        config.load_task(None, ["engine.impl=cuda"])
    # the C engine, or a single device, does not shard the population
    assert workflow.population_mesh(cpu) is None
    assert workflow.population_mesh(config.load_task(None, ["engine.engine=mjx"])) is None


def test_runtime_model_is_measured_on_the_chosen_matcher(task):
    """Without coefficients the runtime model is measured: OpenCV on one core by default (the
    same on any host), the JAX matcher on the current device on request."""
    base = dataclasses.replace(
        task,
        align=dataclasses.replace(task.align, runtime_intercept_s=0.0, runtime_per_template_s=0.0),
        vision=dataclasses.replace(task.vision, runtime_images=1),
    )
    for backend, where in (("opencv", "1 CPU core"), ("jax", jax.devices()[0].device_kind)):
        t = dataclasses.replace(
            base, vision=dataclasses.replace(base.vision, runtime_backend=backend)
        )
        m = api._runtime_model(t)
        assert m.label.startswith(backend) and m.label.endswith(f"(measured, {where})")
        icpt, slope = float(m.intercept_s), float(m.per_template_s)
        assert icpt >= 0 and slope >= 0 and icpt + 36 * slope > 0  # matching takes time


def test_prepare_builds_the_scene_beside_the_vision_state(task, monkeypatch):
    """With the pipeline's `submit` (`schedule.thread_submit`), `api.prepare` computes the vision
    state in its own thread while the scene is built, and an error in the scene is raised at
    once, not after the vision state."""
    import threading
    import time

    from mjxgrip import scene as scene_lib

    submit = schedule.thread_submit("mjxgrip-vision")
    started, release, seen = threading.Event(), threading.Event(), {}

    def slow_vision(vtask, **_):
        seen["vision_thread"] = threading.current_thread().name
        started.set()
        release.wait(60.0)
        return "table", "model", {"source": "test"}

    def scene_while_vision_runs(t, *a, **k):
        seen["vision_running"] = started.wait(10.0) and not release.is_set()
        release.set()
        return build_scene(t, *a, **k)

    build_scene = scene_lib.build_scene
    monkeypatch.setattr(api, "vision_state_for", slow_vision)
    monkeypatch.setattr(scene_lib, "build_scene", scene_while_vision_runs)
    try:
        c = api.prepare(task, submit=submit)
        assert seen == {"vision_thread": "mjxgrip-vision", "vision_running": True}
        assert (c.table, c.runtime_model, c.vision_source) == ("table", "model", {"source": "test"})

        release.clear()

        def broken_scene(*a, **k):
            raise config.ConfigError("finger.length: broken on purpose")

        monkeypatch.setattr(scene_lib, "build_scene", broken_scene)
        t0 = time.perf_counter()
        with pytest.raises(config.ConfigError, match="finger.length"):
            api.prepare(task, submit=submit)
        assert time.perf_counter() - t0 < 30.0  # not the vision state's 60 s
    finally:
        release.set()


@pytest.mark.parametrize(
    ("mesh_mm", "units", "match"),
    [
        # a 60 mm box, jaws that open to 50 mm
        ((60.0, 20.0, 10.0), "mm", r"finger.stroke_mm = 50.0: the open jaws .* 50 mm\) do not "),
        # a 12 mm part read in inches is 305 mm long: the error says which units would fit
        ((12.0, 12.0, 8.0), "in", r"304.8 mm long .*part.units = 'mm' the part would be 12 mm"),
    ],
)
def test_align_refuses_parts_the_open_jaws_cannot_clear(
    tmp_path, monkeypatch, mesh_mm, units, match
):
    """Refused before any simulation: no rollout runs and no output is written."""
    import trimesh

    from mjxgrip import grasp

    def no_rollouts(*args, **kwargs):
        raise AssertionError("a rollout ran for an impossible task")

    monkeypatch.setattr(grasp, "simulate_c", no_rollouts)
    path = tmp_path / "part.stl"
    trimesh.creation.box(mesh_mm).export(path)
    task = config.load_task(
        "smoke", ['part.kind="mesh"', f'part.path="{path}"', f'part.units="{units}"']
    )
    with pytest.raises(config.ConfigError, match=match):
        align.align_report(task, tmp_path / "out", progress=False)
    assert not (tmp_path / "out" / "metrics.json").exists()
    with pytest.raises(config.ConfigError, match=match):
        api.check_design(api.initial_design(task), task)


def test_align_checks_each_designs_jaw_opening(task):
    """A design whose jaws open to 36 mm cannot pick the 37 mm lever, whatever the task says."""
    d = _designs(task, [4.5, 4.5], [5.0, 5.0])
    narrow = d._replace(finger=d.finger._replace(stroke=jnp.asarray([0.05, 0.036], jnp.float32)))
    with pytest.raises(config.ConfigError, match=r"design.finger.stroke\[1\]: .* 36 mm\) do not"):
        api.check_design(narrow, task)
    api.check_design(d, task)


def test_align_notes_a_detected_symmetry_that_the_key_lacks(tmp_path):
    import trimesh

    from mjxgrip import geometry

    path = tmp_path / "pin.stl"
    trimesh.creation.cylinder(radius=6.0, height=8.0, sections=64).export(path)
    task = config.load_task("smoke", ['part.kind="mesh"', f'part.path="{path}"'])
    part = geometry.load_part(task.part)
    with pytest.warns(UserWarning, match=r"looks 'axial' .* part.symmetry = 'none'"):
        rep = align.symmetry_report(task, part)
    assert rep["detected"] == "axial" and "part.symmetry = 'axial'" in rep["note"]
    axial = config.load_task(
        "smoke", ['part.kind="mesh"', f'part.path="{path}"', 'part.symmetry="axial"']
    )
    rep = align.symmetry_report(axial, part)  # no warning: warnings are errors in the tests
    assert "note" not in rep


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("cutdepth", "0.004", r"design.finger.cutdepth is a str"),
        ("cutdepth", [0.004], r"design.finger.cutdepth is a list"),
        ("force", np.array([True]), r"design.finger.force has dtype bool"),
        ("force", np.array([20.0 + 1j]), r"design.finger.force has dtype complex128"),
        ("length", np.zeros((0,), np.float32), r"empty \(D = 0\)"),
    ],
)
def test_check_design_rejects_leaves_evaluate_batch_cannot_take(task, field, value, match):
    d = api.initial_design(task)
    finger = d.finger._replace(**{field: value})
    if field == "length":  # an empty batch: every leaf empty
        finger = jax.tree_util.tree_map(lambda x: np.zeros((0,), np.float32), d.finger)
        d = d._replace(vision=api.VisionParams(np.zeros((0,), np.float32)))
    with pytest.raises((TypeError, ValueError), match=match):
        api.check_design(d._replace(finger=finger), task)


def test_perturb_mode_uniform_is_refused_not_ignored(task, tmp_path):
    t = dataclasses.replace(task, perturb=dataclasses.replace(task.perturb, mode="uniform"))
    with pytest.raises(config.ConfigError, match=r"perturb.mode = 'uniform' .* mjxgrip align"):
        align.align_report(t, tmp_path / "a", progress=False)
    with pytest.raises(config.ConfigError, match=r"perturb.mode = 'uniform' .* mjxgrip run"):
        pipeline.run(t, tmp_path / "r", progress=False)
    with pytest.raises(config.ConfigError, match=r"perturb.mode = 'uniform' .* evaluate_batch"):
        api.task_context(t)
    assert not (tmp_path / "a").exists() and not (tmp_path / "r").exists()
