"""Tests for mjxgrip.optimize: bounded CMA-ES, validation against pycma, joint objective, Pareto
front, checkpoints and the resumable workflow driver. CPU only, tiny sizes."""

from __future__ import annotations

import functools
import json
import logging
import os
import threading
from concurrent.futures import Executor, Future
from pathlib import Path

import cma
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cma.transformations import BoxConstraintsLinQuadTransformation
from jax import monitoring

from mjxgrip import optimize as mo
from mjxgrip import parallel, pipeline
from mjxgrip.config import AlignSpec, ConfigError, OptimizeSpec, TaskSpec

# ---------------------------------------------------------------------------------------------
# Toy objectives


def _noisy_sphere(key, unit):
    """Sphere around 0.3 plus one noise value per generation (the same for every candidate)."""
    noise = 1e-3 * jax.random.normal(key, ())
    f = jnp.sum((unit - 0.3) ** 2, axis=-1) + noise
    key_data = jnp.broadcast_to(jax.random.key_data(key), (unit.shape[0], 2))
    return f, {"f": f, "key_data": key_data}


TRACES = {"count": 0}


def _counted_sphere(key, unit):
    TRACES["count"] += 1  # Python side effect: runs once per trace
    return _noisy_sphere(key, unit)


def _design_problem(key, unit):
    """A synthetic joint problem over (coarseness, capability_a, capability_b) in [0, 1]^3.

    Coarser vision (u0 up) is faster but less accurate; the finger's capability grows with u1, u2
    but over-deep cuts (u1 + u2 > 1.6) break the stress limit. The compensation rate is the
    fraction of 64 vision errors (common random numbers: the same draws for all candidates) that
    the capability covers.
    """
    u0, u1, u2 = unit[:, 0], unit[:, 1], unit[:, 2]
    runtime_s = 0.02 + 0.3 * (1.0 - u0) ** 2
    error_scale = 0.05 + 0.6 * u0
    capability = 0.2 + 0.8 * u1 * u2
    errors = jnp.abs(jax.random.normal(key, (64,)))
    rate = jnp.mean(errors[None, :] * error_scale[:, None] < capability[:, None], axis=1)
    stress_index = 1.6 - (u1 + u2)
    sane = jnp.ones_like(u0)
    fitness = mo.joint_objective(runtime_s, rate, stress_index, sane, target_rate=0.95)
    aux = {"runtime_s": runtime_s, "compensation_rate": rate, "stress_index": stress_index}
    return fitness, aux


SPEC2 = OptimizeSpec(population=8, sigma_init=0.3)
X0_2 = np.array([0.8, 0.1], np.float32)


@pytest.fixture(scope="module")
def step2():
    TRACES["count"] = 0
    return jax.jit(functools.partial(mo.generation_step, objective=_counted_sphere, spec=SPEC2))


# ---------------------------------------------------------------------------------------------
# Bounds


def test_bound_transform_matches_pycma():
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [rng.uniform(-8.0, 8.0, 2000), [-0.6, -0.05, 0.0, 0.05, 0.5, 0.95, 1.0, 1.05, 1.6, 2.2]]
    )
    ref = BoxConstraintsLinQuadTransformation([[0.0, 1.0]])(x.copy())
    got = np.asarray(mo.bound_transform(jnp.asarray(x, jnp.float32)))
    assert got.min() >= 0.0 and got.max() <= 1.0
    # float32 input: |x| <= 8 carries ~1e-6 rounding, the map has slope <= 1
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-6)
    # identity in the interior, exactly
    inner = np.linspace(0.05, 0.95, 101, dtype=np.float32)
    assert np.array_equal(np.asarray(mo.bound_transform(inner)), inner)
    assert np.array_equal(np.asarray(mo.bound_transform_inverse(inner)), inner)


def test_bound_transform_inverse_and_slope():
    u = np.linspace(0.0, 1.0, 1001, dtype=np.float32)
    g = mo.bound_transform_inverse(u)
    assert float(g.min()) == pytest.approx(-0.05, abs=1e-7)
    assert float(g.max()) == pytest.approx(1.05, abs=1e-7)
    np.testing.assert_allclose(np.asarray(mo.bound_transform(g)), u, rtol=0, atol=1e-6)
    slope = jax.vmap(jax.grad(mo.bound_transform))(jnp.array([-0.05, 0.5, 1.05, 0.0, 1.0]))
    # zero slope at the pre-images of the bounds, 1 inside, continuous (1/2) at 0 and 1
    np.testing.assert_allclose(np.asarray(slope), [0.0, 1.0, 0.0, 0.5, 0.5], atol=1e-6)


def test_bounded_search_reaches_the_box_optimum():
    spec = OptimizeSpec(population=8, sigma_init=0.25)
    # interior optimum; corner optimum (1, 0, 0.5); pure noise (the mean random-walks far away)
    centers = jnp.array([[0.4, 0.6, 0.3], [1.3, -0.2, 0.5], [0.5, 0.5, 0.5]])
    signal = jnp.array([1.0, 1.0, 0.0])
    key = jax.random.key(1)

    def run(center, w):
        def objective(k, u):
            noise = jax.random.uniform(k, (u.shape[0],))
            return w * jnp.sum((u - center) ** 2, axis=-1) + (1.0 - w) * noise

        state = mo.init_state(key, jnp.full((3,), 0.5), spec=spec)
        return mo.run_generations(key, state, objective=objective, spec=spec, num_generations=120)

    state, hist = jax.jit(jax.vmap(run))(centers, signal)
    units = np.asarray(hist.unit_params)
    assert units.min() >= 0.0 and units.max() <= 1.0  # every candidate is feasible
    best = np.asarray(state.best_unit)[:2]
    np.testing.assert_allclose(best, np.clip(centers[:2], 0, 1), atol=1e-3)
    assert float(state.best_fitness[0]) < 1e-8  # interior: as if unbounded
    # the genotype mean is shifted back into the transform's base period [-0.6, 1.6) (without
    # the shift the pure-noise run's mean reaches 7.8 here)
    mean = np.asarray(state.es.mean)
    assert mean.min() >= -0.6 and mean.max() < 1.6
    assert float(state.es.std[2]) > 1.0  # the noise run did wander (sigma grew)


# ---------------------------------------------------------------------------------------------
# Generation step: loop vs scan, common random numbers, traces, NaN


def test_loop_equals_scan_and_common_random_numbers(step2):
    key = jax.random.key(0)
    state0 = mo.init_state(key, X0_2, spec=SPEC2)
    state, records = state0, []
    for _ in range(6):
        state, rec = step2(key, state)
        records.append(rec)
    loop = jax.tree.map(lambda *x: jnp.stack(x), *records)
    scan = jax.jit(
        functools.partial(
            mo.run_generations, objective=_noisy_sphere, spec=SPEC2, num_generations=6
        )
    )
    state_s, hist = scan(key, state0)
    for a, b in zip(jax.tree.leaves((state, loop)), jax.tree.leaves((state_s, hist)), strict=True):
        assert a.dtype == b.dtype and np.array_equal(np.asarray(a), np.asarray(b))
    assert int(state.generation) == 6 and int(state.num_evals) == 48
    kd = np.asarray(hist.aux["key_data"])  # (gens, pop, 2)
    assert np.all(kd == kd[:, :1])  # one evaluation key per generation
    assert len({tuple(k) for k in kd[:, 0]}) == 6  # a fresh one each generation
    assert np.array_equal(np.asarray(hist.generation), np.arange(6))
    # the best-so-far is monotone and is one of the evaluated candidates
    best = np.asarray(hist.best_fitness)
    assert np.all(np.diff(best) <= 0)
    flat_f = np.asarray(hist.fitness).reshape(-1)
    assert best[-1] == flat_f.min()
    i = int(np.argmin(flat_f))
    assert np.array_equal(
        np.asarray(state.best_unit), np.asarray(hist.unit_params).reshape(-1, 2)[i]
    )


def test_one_trace_across_steps_and_checkpoint(tmp_path, step2):
    key = jax.random.key(3)
    state = mo.init_state(key, X0_2, spec=SPEC2)
    history = []
    for _ in range(3):
        state, rec = step2(key, state)
        history.append(jax.tree.map(np.asarray, rec))
    mo.save_checkpoint(tmp_path / "c.npz", state, history, meta={"a": 1})
    state_shape, rec_shape = step2.eval_shape(key, state)
    loaded, hist, meta = mo.load_checkpoint(
        tmp_path / "c.npz", state_template=state_shape, record_template=rec_shape
    )
    assert meta == {"a": 1} and len(hist) == 3
    for a, b in zip(jax.tree.leaves(history), jax.tree.leaves(hist), strict=True):
        assert np.array_equal(a, b)
    next_a, rec_a = step2(key, state)
    next_b, rec_b = step2(key, loaded)
    for a, b in zip(
        jax.tree.leaves((next_a, rec_a)), jax.tree.leaves((next_b, rec_b)), strict=True
    ):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    assert TRACES["count"] == 1  # fresh, stepped and loaded states share one trace


def test_nan_fitness_ranks_last():
    spec = OptimizeSpec(population=8, sigma_init=0.3)

    def objective(key, u):
        f = jnp.sum((u - 0.3) ** 2, axis=-1)
        return jnp.where(jnp.arange(u.shape[0]) % 2 == 0, jnp.nan, f)  # half the evals fail

    key = jax.random.key(5)
    state = mo.init_state(key, X0_2, spec=spec)
    run = functools.partial(mo.run_generations, objective=objective, spec=spec, num_generations=40)
    state, hist = jax.jit(run)(key, state)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(state))
    assert float(state.best_fitness) < 1e-4  # from 0.29: still converges on the valid half
    assert np.all(np.isfinite(np.asarray(hist.best_fitness)[1:]))


# ---------------------------------------------------------------------------------------------
# Validation against pycma (issue 4 item 3)

NUM_DIMS = 10
SIGMA0 = 0.5
TARGET = 1e-8
SEEDS = 7


def _sphere(x):
    return (x**2).sum(-1)


def _ellipsoid(x):
    n = x.shape[-1]
    return ((1e6 ** (np.arange(n) / (n - 1))) * x**2).sum(-1)


def _rosenbrock(x):
    return (100.0 * (x[..., 1:] - x[..., :-1] ** 2) ** 2 + (1.0 - x[..., :-1]) ** 2).sum(-1)


FUNCTIONS = {"sphere": _sphere, "ellipsoid": _ellipsoid, "rosenbrock": _rosenbrock}
VALIDATION_SPEC = OptimizeSpec(population=0, sigma_init=SIGMA0, bounds="none")


def _x0s():
    return np.random.default_rng(42).uniform(-1.0, 1.0, (SEEDS, NUM_DIMS)).astype(np.float32)


@pytest.fixture(scope="module")
def our_evals():
    """Evaluations to 1e-8 for every (function, seed): all 21 runs in one compiled while_loop."""
    spec = VALIDATION_SPEC
    fns = list(FUNCTIONS.values())

    def run(index, key, x0):
        objective = lambda k, u: jax.lax.switch(index, fns, u)
        state = mo.init_state(key, x0, spec=spec)
        state = mo.run_until(
            key, state, objective=objective, spec=spec, target_fitness=TARGET, max_generations=3000
        )
        return state.num_evals, state.best_fitness

    index = jnp.repeat(jnp.arange(len(fns)), SEEDS)
    keys = jax.vmap(jax.random.key)(jnp.tile(jnp.arange(SEEDS), len(fns)))
    x0 = jnp.tile(jnp.asarray(_x0s()), (len(fns), 1))
    evals, best = jax.jit(jax.vmap(run))(index, keys, x0)
    evals = np.asarray(evals).reshape(len(fns), SEEDS)
    best = np.asarray(best).reshape(len(fns), SEEDS)
    return {name: (evals[i], best[i]) for i, name in enumerate(FUNCTIONS)}


@pytest.mark.parametrize("name", list(FUNCTIONS))
def test_matches_pycma(name, our_evals):
    f = FUNCTIONS[name]
    pop = mo.population_size(VALIDATION_SPEC, NUM_DIMS)
    assert pop == 10  # the CMA-ES default 4 + floor(3 ln 10), used for both
    evals, best = our_evals[name]
    assert np.all(best <= TARGET), best
    ref = []
    for seed, x0 in enumerate(_x0s()):
        opts = {"popsize": pop, "ftarget": TARGET, "seed": seed + 1, "verbose": -9}
        es = cma.CMAEvolutionStrategy(x0.astype(np.float64), SIGMA0, opts)
        while not es.stop():
            xs = es.ask()
            es.tell(xs, f(np.asarray(xs)).tolist())
        if "ftarget" in es.stop():
            ref.append(es.countevals)
    # pycma (run 5, same x0) can end in Rosenbrock's local minimum f = 3.99; its median is taken
    # over the runs that reach the target, ours over all runs (which all reach it, see above).
    assert len(ref) >= SEEDS - 1, ref
    ratio = np.median(evals) / np.median(ref)
    print(f"\n{name}: median evals ours {np.median(evals)}, pycma {np.median(ref)}: {ratio:.3f}")
    assert ratio <= 1.3, (name, sorted(evals.tolist()), sorted(ref), ratio)


# ---------------------------------------------------------------------------------------------
# Joint objective and Pareto front


def test_joint_objective_closed_form_and_ordering():
    spec = OptimizeSpec()  # runtime_ref 0.1 s, penalty 1e4, margin weight 0.1
    j = lambda rt, rate, stress=0.5, sane=1.0: float(
        mo.joint_objective(rt, rate, stress, sane, target_rate=0.99, spec=spec)
    )
    # closed form: 0.2/0.1 + 1e4 * (0.02 shortfall + 0.1 overstress)
    assert j(0.2, 0.97, stress=-0.1) == pytest.approx(2.0 + 1e4 * 0.12, rel=1e-6)
    assert j(0.2, 1.0) == pytest.approx(2.0 - 0.1 * 0.01, rel=1e-6)
    # feasible designs rank by runtime; the surplus tie-break cannot overturn 1 ms
    assert j(0.05, 0.99) < j(0.2, 0.99)
    assert j(0.100, 0.99) < j(0.101, 1.0)
    assert j(0.2, 1.0) < j(0.2, 0.995) < j(0.2, 0.99)
    # one grasp in 1024 short of the target loses against a 5x slower feasible design
    assert j(0.001, 0.99 - 1 / 1024) > j(0.5, 0.99)
    # continuous at the constraint, monotone in the shortfall
    assert abs(j(0.2, 0.99 - 1e-6) - j(0.2, 0.99)) < 1e-1
    assert j(0.2, 0.90) > j(0.2, 0.95) > j(0.2, 0.98)
    # manufacturability
    assert j(0.2, 0.99, stress=-0.01) > j(0.2, 0.99, stress=0.0)
    assert j(0.2, 0.99, sane=False) >= 1e4
    assert j(0.2, 0.99, sane=0.0) == j(0.2, 0.99, sane=False)
    # failures are finite and worst
    assert j(np.nan, 0.99) == mo.FAILED_FITNESS
    assert j(0.2, np.inf) == mo.FAILED_FITNESS
    vec = mo.joint_objective(
        jnp.ones((4, 3)), jnp.full((3,), 0.5), 0.0, True, target_rate=AlignSpec().target_rate
    )
    assert vec.shape == (4, 3) and vec.dtype == jnp.float32


def _brute_front(rt, mg, ok):
    keep = []
    for i in range(len(rt)):
        if not ok[i]:
            continue
        dominated = any(
            ok[k]
            and rt[k] <= rt[i]
            and mg[k] >= mg[i]
            and (rt[k] < rt[i] or mg[k] > mg[i] or k < i)
            for k in range(len(rt))
            if k != i
        )
        if not dominated:
            keep.append(i)
    return sorted(keep, key=lambda i: (rt[i], i))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pareto_front_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    rt = rng.integers(0, 12, 150).astype(float)  # integers: many ties and duplicates
    mg = rng.integers(-6, 6, 150).astype(float) / 10
    rt[::17] = np.nan
    valid = rng.random(150) > 0.2
    front = mo.pareto_front(rt, mg, valid=valid)
    ok = valid & np.isfinite(rt) & np.isfinite(mg)
    assert front.tolist() == _brute_front(rt, mg, ok)
    assert np.all(np.diff(rt[front]) > 0) and np.all(np.diff(mg[front]) > 0)
    with pytest.raises(ValueError, match="shape"):
        mo.pareto_front(rt, mg[:-1])


# ---------------------------------------------------------------------------------------------
# Checkpoints


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch, step2):
    key = jax.random.key(0)
    state = mo.init_state(key, X0_2, spec=SPEC2)
    state1, rec = step2(key, state)
    path = tmp_path / "ckpt.npz"
    mo.save_checkpoint(path, state1, [rec], meta={"gen": 1})
    state2, rec2 = step2(key, state1)

    def crash(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="disk full"):
        mo.save_checkpoint(path, state2, [rec, rec2], meta={"gen": 2})
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.npz"]  # no temp file left
    shapes = step2.eval_shape(key, state)
    loaded, hist, meta = mo.load_checkpoint(
        path, state_template=shapes[0], record_template=shapes[1]
    )
    assert meta == {"gen": 1} and int(loaded.generation) == 1 and len(hist) == 1
    # a template of another run (3 parameters instead of 2) is rejected, naming the field
    other = mo.init_state(key, np.full(3, 0.5, np.float32), spec=SPEC2)
    with pytest.raises(ValueError, match=r"state\.es\.\w+ is float32\[2\], expected float32\[3\]"):
        mo.load_checkpoint(path, state_template=other)
    (tmp_path / "bad.npz").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"bad.npz is not an .npz archive"):
        mo.load_checkpoint(tmp_path / "bad.npz", state_template=shapes[0])


# ---------------------------------------------------------------------------------------------
# Workflow: resume == uninterrupted


def _task(num_generations=6, **kw):
    spec = OptimizeSpec(num_generations=num_generations, population=8, sigma_init=0.2, **kw)
    return TaskSpec(optimize=spec, align=AlignSpec(target_rate=0.95))


X0_3 = np.array([0.9, 0.3, 0.3], np.float32)  # coarse vision, weak fingers: cannot compensate


class _Interrupt(Exception):
    pass


def test_workflow_resume_equals_uninterrupted(tmp_path):
    task = _task()
    full = pipeline.optimize_task(
        task, tmp_path / "a", evaluate=_design_problem, x0=X0_3, progress=False
    )
    assert full.can_compensate is False and full.resumed_from is None
    assert full.best_fitness < full.initial["fitness"]  # the optimizer improves the design
    assert len(full.history) == 6 and int(full.state.generation) == 6

    def interrupt(gen, record):
        if gen == 2:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        pipeline.optimize_task(
            task,
            tmp_path / "b",
            evaluate=_design_problem,
            x0=X0_3,
            progress=False,
            on_generation=interrupt,
        )
    seen = []
    resumed = pipeline.optimize_task(
        task,
        tmp_path / "b",
        evaluate=_design_problem,
        x0=X0_3,
        progress=False,
        resume=True,
        on_generation=lambda gen, rec: seen.append(gen),
    )
    assert resumed.resumed_from == 3 and seen == [3, 4, 5]  # it did not start over
    for a, b in zip(
        jax.tree.leaves((full.state, full.history)),
        jax.tree.leaves((resumed.state, resumed.history)),
        strict=True,
    ):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    ja = json.loads((tmp_path / "a" / "optimization.json").read_text())
    jb = json.loads((tmp_path / "b" / "optimization.json").read_text())
    for k in ("best", "generations", "pareto_front", "num_evals", "initial"):
        assert ja[k] == jb[k], k
    assert jb["resumed_from_generation"] == 3
    # the report: Pareto front of what was evaluated, figures
    front = ja["pareto_front"]
    assert front and all(e["runtime_s"] > 0 for e in front)
    rts = [e["runtime_s"] for e in front]
    mgs = [e["compensation_margin"] for e in front]
    assert rts == sorted(rts) and mgs == sorted(mgs)
    for role in ("convergence_png", "pareto_png"):
        assert Path(full.paths[role]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a checkpoint from another task is refused
    with pytest.raises(ConfigError, match=r"differs in \['optimize.seed'\]"):
        pipeline.optimize_task(
            _task(seed=1),
            tmp_path / "b",
            evaluate=_design_problem,
            x0=X0_3,
            progress=False,
            resume=True,
        )


class _HeldExecutor(Executor):
    """Runs nothing until `release()`: shows whether the submitter waited for its jobs."""

    def __init__(self):
        self.jobs = []

    def submit(self, fn, /, *args, **kwargs):
        future = Future()
        self.jobs.append((future, fn, args, kwargs))
        return future

    def release(self):
        for future, fn, args, kwargs in self.jobs:
            try:
                future.set_result(fn(*args, **kwargs))
            except BaseException as e:  # noqa: BLE001 - handed on through the future
                future.set_exception(e)


def test_workflow_renders_its_plots_in_the_background(tmp_path):
    """With `background`, optimize_task returns before its two plots are rendered (the
    re-selection runs meanwhile in `mjxgrip run`); their future writes them."""
    held = _HeldExecutor()
    res = pipeline.optimize_task(
        _task(), tmp_path, evaluate=_design_problem, x0=X0_3, progress=False, background=held
    )
    plots = [Path(res.paths[role]) for role in ("convergence_png", "pareto_png")]
    assert res.plots is not None and len(held.jobs) == 1
    assert not any(p.exists() for p in plots)  # not rendered before returning
    assert json.loads((tmp_path / "optimization.json").read_text())["optimized"] is True
    held.release()
    res.plots.result()
    for p in plots:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_init_state_on_the_host_equals_the_traced_one():
    """`init_state` on concrete inputs runs as one CPU program and puts its state on the default
    device; it equals the state traced into a caller's program, bit for bit."""
    key = jax.random.key(3)
    for spec in (SPEC2, OptimizeSpec(population=6, sigma_init=0.1, bounds="none")):
        host = mo.init_state(key, X0_2, spec=spec)
        traced = jax.jit(lambda k, x, spec=spec: mo.init_state(k, x, spec=spec))(key, X0_2)
        for a, b in zip(jax.tree.leaves(host), jax.tree.leaves(traced), strict=True):
            assert isinstance(a, jax.Array) and a.devices() == {jax.devices()[0]}
            assert a.dtype == b.dtype and a.shape == b.shape
            assert np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)


def test_run_keys_on_the_host_equal_the_eager_ones():
    """`run_keys` (one CPU program, `parallel.host_keys`) gives the same bits as `jax.random.key`
    and `generation_keys` op by op, as key arrays on the default device; seeds over the whole
    allowed range."""
    for seed, gen in ((0, 0), (7, 3), (2**31, 0), (2**32 - 1, 29)):
        key, k_eval = mo.run_keys(seed, gen)
        ref = jax.random.key(seed)
        for a, b in ((key, ref), (k_eval, mo.generation_keys(ref, gen)[1])):
            assert a.dtype == b.dtype and a.shape == b.shape
            assert a.devices() == {jax.devices()[0]}
            assert np.array_equal(jax.random.key_data(a), jax.random.key_data(b)), (seed, gen)
    assert not np.array_equal(
        jax.random.key_data(mo.run_keys(7, 3)[1]), jax.random.key_data(mo.run_keys(7, 4)[1])
    )

    # any pytree of key arrays, e.g. the re-selection's split of a folded key
    def draws(seed, n):
        return {"k": jax.random.split(jax.random.fold_in(jax.random.key(seed), 9), n)}

    got, want = parallel.host_keys(draws, 11, 3), draws(11, 3)
    assert got["k"].shape == (3,) and got["k"].dtype == want["k"].dtype
    assert np.array_equal(jax.random.key_data(got["k"]), jax.random.key_data(want["k"]))


def test_workflow_stops_when_the_initial_design_compensates(tmp_path):
    x0 = np.array([0.1, 0.9, 0.7], np.float32)  # fine vision, strong fingers
    res = pipeline.optimize_task(_task(), tmp_path, evaluate=_design_problem, x0=x0, progress=False)
    assert res.can_compensate is True and res.history == []
    assert res.initial["aux"]["compensation_rate"] >= 0.95
    assert json.loads((tmp_path / "optimization.json").read_text())["optimized"] is False


def test_workflow_compiles_ahead_once_each(tmp_path, caplog):
    """The initial evaluation and the generation step are compiled ahead, side by side, and the
    calls run that compiled code (no second compile); a `compile_ahead` program is traced on
    the calling thread (a MuJoCo Warp trace beside a running Warp launch crashes) and compiled
    in the pool, and its failure is a warning, not an error."""
    traced = []

    def _after_the_generations(x):
        return jnp.cos(x) * 3.0

    def ahead():
        traced.append(threading.current_thread())
        return jax.jit(_after_the_generations).lower(jnp.ones(3))

    def broken():
        raise RuntimeError("no compiler today")

    compiles = []

    def on_compile(event, duration, fun_name="", **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append((fun_name, threading.current_thread().name))

    objective = functools.partial(_design_problem)  # a new objective: nothing compiled yet
    monitoring.register_event_duration_secs_listener(on_compile)
    try:
        with caplog.at_level(logging.WARNING):
            res = pipeline.optimize_task(
                _task(num_generations=2),
                tmp_path,
                evaluate=objective,
                x0=X0_3,
                progress=False,
                compile_ahead=[ahead, broken],
            )
    finally:
        monitoring.unregister_event_duration_listener(on_compile)
    assert len(res.history) == 2
    for name in ("jit(generation_step)", "jit(call_objective)", "jit(_after_the_generations)"):
        threads = [t for f, t in compiles if f == name]  # one compile, in the pool
        assert len(threads) == 1 and threads[0].startswith("mjxgrip-compile"), compiles
    assert traced == [threading.current_thread()]
    assert any(
        "compiling ahead failed (no compiler today)" in r.getMessage() for r in caplog.records
    )


def _bowl(key, unit):
    """Noise-free bowl whose minimum is at 0.5 in every coordinate."""
    return jnp.sum((unit - 0.5) ** 2, -1)


def test_forced_optimization_never_reports_worse_than_the_start(tmp_path):
    # Started at the optimum, one generation samples only worse candidates: the result is x0.
    x0 = np.full((3,), 0.5, np.float32)
    res = pipeline.optimize_task(
        _task(num_generations=1),
        tmp_path,
        evaluate=_bowl,
        x0=x0,
        progress=False,
        optimize_if_compensates=True,
    )
    assert len(res.history) == 1
    assert np.min(res.history[0].fitness) > 0.0  # every candidate is worse than the start
    assert res.best_fitness == 0.0 and np.array_equal(res.best_unit, x0)
    assert json.loads((tmp_path / "optimization.json").read_text())["best"]["fitness"] == 0.0


# ---------------------------------------------------------------------------------------------
# Bad input


def test_bad_inputs_give_clear_errors(tmp_path):
    key = jax.random.key(0)
    with pytest.raises(ValueError, match=r"out of range: allowed \[0, 1\]"):
        mo.init_state(key, np.array([0.5, 1.2]), spec=SPEC2)
    with pytest.raises(ValueError, match="non-finite"):
        mo.init_state(key, np.array([0.5, np.nan]), spec=SPEC2)
    with pytest.raises(ValueError, match=r"shape \(n,\)"):
        mo.init_state(key, np.zeros((2, 2)), spec=SPEC2)
    state = mo.init_state(key, X0_2, spec=SPEC2)
    trace = lambda objective: jax.eval_shape(
        functools.partial(mo.generation_step, objective=objective, spec=SPEC2), key, state
    )
    with pytest.raises(ValueError, match=r"fitness of shape \(\).*expected \(8,\)"):
        trace(lambda k, u: jnp.sum(u))
    with pytest.raises(ValueError, match=r"aux leaf \['runtime_s'\].*\(8, \.\.\.\)"):
        trace(lambda k, u: (jnp.sum(u, -1), {"runtime_s": jnp.zeros(3)}))
    for kw, field in [
        ({"sigma_init": 0.0}, "optimize.sigma_init"),
        ({"bounds": "clip"}, "optimize.bounds"),
        ({"population": 1}, "optimize.population"),
        ({"penalty_weight": -1.0}, "optimize.penalty_weight"),
        ({"checkpoint_every": -1}, "optimize.checkpoint_every"),
    ]:
        with pytest.raises(ConfigError, match=field):
            OptimizeSpec(**kw)
    with pytest.raises(ValueError, match="param_names"):
        pipeline.optimize_task(
            _task(), tmp_path / "x", evaluate=_design_problem, x0=X0_3, param_names=["a"]
        )
    assert not (tmp_path / "x").exists()


# ---------------------------------------------------------------------------------------------
# The public entry: CMA-ES on a user's own objective


def test_minimize_a_bounded_rosenbrock_like_pycma():
    """`mjxgrip.minimize` on a 4-D Rosenbrock whose optimum the box cuts off (x1 <= 0.8): it
    reaches pycma's constrained optimum (pycma with the same bound transform, float64)."""
    import mjxgrip

    lo, hi = np.full(4, -2.0), np.array([0.8, 0.8, 2.0, 2.0])
    x0 = np.full(4, -1.0)

    def rosen(x):
        return (100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2).sum()

    res = jax.jit(
        lambda k: mjxgrip.minimize(k, rosen, x0, lower=lo, upper=hi, num_generations=400)
    )(jax.random.key(0))
    es = cma.CMAEvolutionStrategy(
        x0, 0.25 * 2.8, {"bounds": [lo.tolist(), hi.tolist()], "seed": 1, "verbose": -9}
    )
    es.optimize(lambda x: float(rosen(np.asarray(x))))
    f_ref, x_ref = es.result.fbest, np.asarray(es.result.xbest)
    assert x_ref[0] == pytest.approx(0.8, abs=1e-9)  # on the bound: the box is active
    x, f = np.asarray(res.x, np.float64), float(res.fun)
    assert np.all((lo <= x) & (x <= hi))
    # Tolerances: our objective runs in float32, whose rounding near f* ~ 0.5 is a few ulps
    # (ulp(0.5) = 6e-8): |f - f*| <= 16 ulps = 1e-6. Along the free coordinates f - f* ~
    # dx' H dx / 2, so the point agrees to sqrt(2 * 1e-6 / lambda_min(H)); the bound one to
    # float32 rounding of 0.8.
    f_tol = 16 * np.spacing(np.float32(0.5))
    assert abs(f - f_ref) <= f_tol, (f, f_ref)
    h = jax.hessian(lambda z: rosen(jnp.concatenate([jnp.asarray(x_ref[:1]), z])))(
        jnp.asarray(x_ref[1:])
    )
    lam = float(np.linalg.eigvalsh(np.asarray(h, np.float64)).min())
    assert lam > 0
    np.testing.assert_allclose(x[1:], x_ref[1:], atol=np.sqrt(2 * f_tol / lam))
    assert x[0] == pytest.approx(0.8, abs=1e-6)
    assert int(res.num_evals) == 400 * mo.population_size(OptimizeSpec(population=0), 4)


def test_minimize_bad_bounds_are_clear():
    import mjxgrip

    with pytest.raises(ValueError, match="lower < upper"):
        mjxgrip.minimize(jax.random.key(0), jnp.sum, np.zeros(2), lower=1.0, upper=0.0)
    with pytest.raises(ValueError, match=r"x0 entries \[1\] are outside"):
        mjxgrip.minimize(jax.random.key(0), jnp.sum, np.array([0.0, 3.0]), lower=-1, upper=1)
