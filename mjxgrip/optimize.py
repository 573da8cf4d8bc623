"""Joint optimization: bounded CMA-ES over normalized parameters, the joint objective, Pareto
front, checkpoints and the workflow driver.

Search space. Every optimizable quantity (finger parameters, vision parameters) is mapped by the
caller to a normalized coordinate in [0, 1]; the optimizer sees only `unit_params`, an array of
shape (pop, n) with entries in [0, 1]. The caller maps it back to physical designs.

Objective contract. An objective is a pure JAX function

    objective(key, unit_params) -> (fitness, aux)   # or just fitness

with `unit_params` (pop, n) float32, `fitness` (pop,) float32, lower is better, and `aux` a pytree
of arrays with the leading axis (pop,) (per-design metrics: `runtime_s`, `compensation_rate`, ...).
All candidates of one generation receive the SAME `key` (common random numbers: a better rank
reflects a better design, not luckier perturbations). `mjxgrip.evaluate_batch` plugs in through a
small adapter that maps unit params to a `Design` and returns `(metrics.objective, metrics)`.

Bounds: pycma's periodic linear-quadratic transform (`BoundTransform`). CMA-ES samples in an
unbounded genotype space; each coordinate is mapped into [0, 1] by a C^1 periodic map that is the
identity on [0.05, 0.95], quadratic into each bound and mirrored beyond it (Hansen's
`BoxConstraintsLinQuadTransformation`, re-implemented in jnp and tested against pycma). Why this
method and not the others:

- every candidate is feasible by construction, so no evaluation (a batch of grasp rollouts and
  rendered scenes) is wasted on a design the geometry cannot build, and the batch keeps its
  static shape (resampling would need a data-dependent number of draws);
- the CMA-ES updates stay exactly those of the unbounded algorithm (evosax's CMA_ES is used
  unchanged), so its invariances and learning rates hold; in the interior the map is the
  identity, so an interior optimum is found as if there were no bounds;
- clipping/projection would create plateaus (many genotypes -> one design, ties in the ranking)
  and drag the mean far outside the box; a penalty needs a tuned, problem-dependent weight.
  The transform's slope vanishes at the bound, so an optimum on the bound is approached by the
  genotype mean converging to the pre-image of the bound, without a plateau.

The map is periodic with period 2.2; whenever the genotype mean leaves the base period it is
shifted back by a whole number of periods after `tell` (the sampled designs are invariant to
this shift; it only keeps float32 precision).

Keys. `generation_step(key, state)` derives everything from `key` (the run's root key) and the
generation counter held in `state`: `fold_in(key, generation)` split into ask / evaluate / tell
keys. A Python loop of generation steps, a `lax.scan` over them and a run resumed from a
checkpoint therefore produce identical results.

Float32 throughout; library functions are pure and un-jitted (the caller jits with
`static_argnames=("objective", "spec")`), except the host-side Pareto front, checkpoints and the
workflow driver.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import logging
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjxgrip._jax import host_jit, host_keys
from mjxgrip.cache import load_npz
from mjxgrip.config import ConfigError, InputError, OptimizeSpec, TaskSpec, task_to_dict
from mjxgrip.files import atomic_write

log = logging.getLogger("mjxgrip")

__all__ = [
    "Objective",
    "OptState",
    "GenerationRecord",
    "FAILED_FITNESS",
    "population_size",
    "bound_transform",
    "bound_transform_inverse",
    "generation_keys",
    "run_keys",
    "init_state",
    "generation_step",
    "run_generations",
    "run_until",
    "minimize",
    "MinimizeResult",
    "compensation_margin",
    "joint_objective",
    "pareto_front",
    "save_checkpoint",
    "check_resumable",
    "run_meta",
    "CHECKPOINT_FILE",
    "load_checkpoint",
]

Objective = Callable[[jax.Array, jax.Array], Any]
"""`objective(key, unit_params (pop, n)) -> fitness (pop,)` or `(fitness, aux)`; lower is better."""

FAILED_FITNESS = 1e9
"""Joint-objective value of a design whose metrics are not finite (simulation failure)."""

# pycma BoxConstraintsLinQuadTransformation for [lb, ub] = [0, 1] with its default margin
# `margin_width2`: al = au = min((ub - lb) / 2, max(1, |bound|) / 20) = 0.05.
_LB, _UB, _AL, _AU = 0.0, 1.0, 0.05, 0.05
_PERIOD = 2.0 * (_UB - _LB + _AL + _AU)  # 2.2
_START = _LB - 2.0 * _AL - (_UB - _LB) / 2.0  # -0.6, start of the base period
_STOP = _UB + 2.0 * _AU + (_UB - _LB) / 2.0  # 1.6 = _START + _PERIOD

# Smallest CMA-ES step size: far below float32 resolution of a unit coordinate, it only keeps a
# collapsed distribution from dividing by zero (NaN) in evosax's update.
_STD_MIN = 1e-10

_CHECKPOINT_FORMAT = 1
# the checkpoint's name in a run folder (`pipeline.optimize_task`)
CHECKPOINT_FILE = "checkpoint.npz"


# ---------------------------------------------------------------------------------------------
# State and records


class OptState(NamedTuple):
    """Optimizer state (a pytree of arrays; checkpointed as is).

    Attributes:
      es: evosax CMA-ES state in genotype space (mean (n,), std (), C (n, n), paths, ...).
      generation: int32 (), number of completed generations.
      num_evals: int32 (), number of objective evaluations so far.
      best_unit: float32 (n,), best design so far in unit space (x0 before the first generation).
      best_fitness: float32 (), its fitness (inf before the first generation).
    """

    es: Any
    generation: jax.Array
    num_evals: jax.Array
    best_unit: jax.Array
    best_fitness: jax.Array


class GenerationRecord(NamedTuple):
    """What one generation evaluated (leading axis `pop` on the candidate fields).

    Attributes:
      generation: int32 (), index of this generation (0-based).
      unit_params: float32 (pop, n), the evaluated candidates in unit space.
      fitness: float32 (pop,), their fitness (lower is better; NaN = failed evaluation).
      aux: the objective's aux pytree, leaves (pop, ...).
      best_fitness: float32 (), best fitness so far, this generation included.
      best_unit: float32 (n,), the design that has it.
      mean_unit: float32 (n,), the CMA-ES mean after this generation, mapped into unit space.
      sigma: float32 (), the CMA-ES step size after this generation (genotype units).
    """

    generation: jax.Array
    unit_params: jax.Array
    fitness: jax.Array
    aux: Any
    best_fitness: jax.Array
    best_unit: jax.Array
    mean_unit: jax.Array
    sigma: jax.Array


def population_size(spec: OptimizeSpec, num_dims: int) -> int:
    """The population: `spec.population`, or the CMA-ES default 4 + floor(3 ln n) when it is 0."""
    if num_dims < 1:
        raise ValueError(f"num_dims = {num_dims} is out of range: need at least 1 parameter")
    if spec.population:
        return int(spec.population)
    return 4 + int(math.floor(3.0 * math.log(num_dims)))


@functools.lru_cache(maxsize=64)
def _strategy(num_dims: int, population: int):
    from evosax.algorithms import CMA_ES  # heavy: lazy

    # evosax computes a few constants with jnp in __init__; build them eagerly even when the
    # first call happens while tracing, so no tracer is cached on the strategy object.
    with jax.ensure_compile_time_eval():
        return CMA_ES(population, np.zeros((num_dims,), np.float32))


def _es_params(strategy, spec: OptimizeSpec):
    # evosax's defaults are Hansen's (2016) tutorial settings: weights with active (negative)
    # part, c_c, c_1, c_mu, c_sigma, d_sigma; in float32 they reach pycma's evaluation counts
    # (tests/test_optimize.py::test_matches_pycma), so only the step size is set here.
    return strategy.default_params.replace(
        std_init=jnp.asarray(spec.sigma_init, jnp.float32),
        std_min=jnp.asarray(_STD_MIN, jnp.float32),
        std_max=jnp.asarray(1e8, jnp.float32),
    )


def _canonical(tree):
    # Strong (non-weak) dtypes so that a fresh state, a stepped state and a state loaded from a
    # checkpoint have identical avals: one trace of the jitted step serves all of them. NumPy
    # values (strong already) are transferred: `jnp.asarray` of one compiles a program per shape.
    def strong(x):
        if isinstance(x, np.ndarray | np.generic):
            return jax.device_put(x)
        return jnp.asarray(x, dtype=jnp.asarray(x).dtype)

    return jax.tree.map(strong, tree)


# ---------------------------------------------------------------------------------------------
# Bounds


def bound_transform(genotype: jax.Array) -> jax.Array:
    """Map unbounded CMA-ES coordinates into [0, 1] (pycma's linear-quadratic periodic map).

    Identity on [0.05, 0.95]; quadratic on [-0.05, 0.05] and [0.95, 1.05] with zero slope at
    -0.05 and 1.05 (which map to the bounds); mirrored beyond, periodic with period 2.2.

    Args:
      genotype: float array, any shape.

    Returns:
      Array of the same shape with entries in [0, 1].
    """
    y = jnp.asarray(genotype, jnp.float32)
    far = (y < _START) | (y > _STOP)
    y = jnp.where(far, y - _PERIOD * jnp.floor((y - _START) / _PERIOD), y)
    y = jnp.where(y > _UB + _AU, y - 2.0 * (y - _UB - _AU), y)
    y = jnp.where(y < _LB - _AL, y + 2.0 * (_LB - _AL - y), y)
    y = jnp.where(y < _LB + _AL, _LB + (y - (_LB - _AL)) ** 2 / (4.0 * _AL), y)
    y = jnp.where(y > _UB - _AU, _UB - (y - (_UB + _AU)) ** 2 / (4.0 * _AU), y)
    return jnp.clip(y, _LB, _UB)


def bound_transform_inverse(unit: jax.Array) -> jax.Array:
    """The genotype in [-0.05, 1.05] that `bound_transform` maps to `unit` (entries in [0, 1])."""
    u = jnp.clip(jnp.asarray(unit, jnp.float32), _LB, _UB)
    lo = _LB - _AL + 2.0 * jnp.sqrt(_AL * (u - _LB))
    hi = _UB + _AU - 2.0 * jnp.sqrt(_AU * (_UB - u))
    return jnp.where(u < _LB + _AL, lo, jnp.where(u > _UB - _AU, hi, u))


def _fold_mean(mean: jax.Array) -> jax.Array:
    # Shift by whole periods only (exactly invariant for the sampled designs); no mirroring,
    # which would flip coordinates of C and the evolution paths.
    far = (mean < _START) | (mean > _STOP)
    return jnp.where(far, mean - _PERIOD * jnp.floor((mean - _START) / _PERIOD), mean)


def _to_unit(genotype: jax.Array, spec: OptimizeSpec) -> jax.Array:
    return bound_transform(genotype) if spec.bounds == "transform" else genotype


# ---------------------------------------------------------------------------------------------
# CMA-ES


def generation_keys(key: jax.Array, generation) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The (ask, evaluate, tell) keys of one generation: `split(fold_in(key, generation), 3)`."""
    k_ask, k_eval, k_tell = jax.random.split(jax.random.fold_in(key, generation), 3)
    return k_ask, k_eval, k_tell


def _run_keys(seed: int, generation: int) -> tuple[jax.Array, jax.Array]:
    key = jax.random.key(seed)
    return key, generation_keys(key, generation)[1]


def run_keys(seed: int, generation: int = 0) -> tuple[jax.Array, jax.Array]:
    """`(jax.random.key(seed), generation_keys(that key, generation)[1])`: a run's key and the
    key of its evaluation at `generation`, on the default device, computed on the host
    (`parallel.host_keys`: eagerly they are six device programs, each compiled on its own on
    a GPU). The same bits as those calls."""
    return host_keys(_run_keys, seed, generation)


def _concrete(x) -> np.ndarray | None:
    try:
        return np.asarray(x)
    except jax.errors.TracerArrayConversionError:
        return None


def init_state(key: jax.Array, x0_unit: jax.Array, *, spec: OptimizeSpec) -> OptState:
    """The initial optimizer state, centred on the initial design.

    Args:
      key: PRNG key (CMA-ES initialization is deterministic; the key is kept for the convention).
      x0_unit: float (n,), the initial design in unit space; in [0, 1] when `spec.bounds` is
        "transform".
      spec: optimizer settings (step size `sigma_init`, `population`, `bounds`).

    Returns:
      `OptState` with generation 0.

    Raises:
      ValueError: `x0_unit` is not a non-empty vector, or (when concrete) is not finite or not
        in [0, 1].
    """
    x0 = jnp.asarray(x0_unit, jnp.float32)
    if x0.ndim != 1 or x0.shape[0] < 1:
        raise ValueError(f"x0_unit must have shape (n,) with n >= 1, got {x0.shape}")
    values = _concrete(x0)
    if values is not None:
        if not np.all(np.isfinite(values)):
            raise ValueError(
                f"x0_unit has non-finite entries at {np.flatnonzero(~np.isfinite(values)).tolist()}"
            )
        if spec.bounds == "transform" and (values.min() < 0.0 or values.max() > 1.0):
            bad = np.flatnonzero((values < 0.0) | (values > 1.0)).tolist()
            raise ValueError(f"x0_unit entries {bad} are out of range: allowed [0, 1]")
    if values is None or isinstance(key, jax.core.Tracer):  # under a trace: part of it
        return _canonical(_init_state_arrays(key, x0, spec))
    # Else one program on the CPU, then onto the default device: run op by op, its few dozen
    # array operations each compiled on their own took 3.7 s on an H100. Compiled once per
    # number of parameters and the settings the state depends on (not, e.g., per seed).
    used = dataclasses.replace(
        OptimizeSpec(), population=spec.population, bounds=spec.bounds, sigma_init=spec.sigma_init
    )
    return _canonical(_init_state_host(key, x0, used))


def _init_state_arrays(key: jax.Array, x0: jax.Array, spec: OptimizeSpec) -> OptState:
    num_dims = x0.shape[0]
    strategy = _strategy(num_dims, population_size(spec, num_dims))
    mean = bound_transform_inverse(x0) if spec.bounds == "transform" else x0
    es = strategy.init(key, mean, _es_params(strategy, spec))
    return OptState(
        es=es,
        generation=jnp.zeros((), jnp.int32),
        num_evals=jnp.zeros((), jnp.int32),
        best_unit=_to_unit(mean, spec),
        best_fitness=jnp.asarray(jnp.inf, jnp.float32),
    )


_init_state_host = host_jit(_init_state_arrays, static_argnums=2)


def call_objective(objective: Objective, key: jax.Array, unit: jax.Array):
    """`objective(key, unit)` as `(fitness (pop,), aux)`, with its shapes and dtype checked."""
    out = objective(key, unit)
    fitness, aux = out if isinstance(out, tuple) else (out, {})
    fitness = jnp.asarray(fitness)
    pop = unit.shape[0]
    if fitness.shape != (pop,):
        raise ValueError(
            f"objective returned fitness of shape {fitness.shape}: expected ({pop},), one value "
            "per candidate"
        )
    if not jnp.issubdtype(fitness.dtype, jnp.floating):
        raise ValueError(f"objective returned fitness of dtype {fitness.dtype}: expected float")
    for path, leaf in jax.tree_util.tree_flatten_with_path(aux)[0]:
        shape = jnp.shape(leaf)
        if not shape or shape[0] != pop:
            raise ValueError(
                f"objective aux leaf {jax.tree_util.keystr(path)} has shape {shape}: every aux "
                f"leaf needs the leading candidate axis ({pop}, ...)"
            )
    return fitness.astype(jnp.float32), aux


def generation_step(
    key: jax.Array, state: OptState, *, objective: Objective, spec: OptimizeSpec
) -> tuple[OptState, GenerationRecord]:
    """One CMA-ES generation: ask -> objective -> tell, with common random numbers.

    Args:
      key: the run's root PRNG key (the same every generation; the generation's keys are derived
        from it and `state.generation` by `generation_keys`).
      state: current `OptState`.
      objective: `objective(key, unit_params (pop, n)) -> fitness (pop,)` or `(fitness, aux)`;
        called once with one key for the whole population. Must be hashable when jitted
        (functions are).
      spec: optimizer settings (static).

    Returns:
      `(new_state, record)`; `record` is the generation's `GenerationRecord`. NaN fitness ranks
      last and never becomes the best.
    """
    num_dims = state.best_unit.shape[-1]
    strategy = _strategy(num_dims, population_size(spec, num_dims))
    params = _es_params(strategy, spec)
    k_ask, k_eval, k_tell = generation_keys(key, state.generation)

    with jax.named_scope("ask"):
        genotypes, es = strategy.ask(k_ask, state.es, params)
        unit = _to_unit(genotypes, spec)
    with jax.named_scope("evaluate"):
        fitness, aux = call_objective(objective, k_eval, unit)
    with jax.named_scope("tell"):
        es, _ = strategy.tell(k_tell, genotypes, fitness, es, params)
        if spec.bounds == "transform":
            es = es.replace(mean=_fold_mean(es.mean))

    ranked = jnp.where(jnp.isnan(fitness), jnp.inf, fitness)
    i = jnp.argmin(ranked)
    better = ranked[i] < state.best_fitness
    best_fitness = jnp.where(better, ranked[i], state.best_fitness)
    best_unit = jnp.where(better, unit[i], state.best_unit)
    new_state = _canonical(
        OptState(
            es=es,
            generation=state.generation + 1,
            num_evals=state.num_evals + unit.shape[0],
            best_unit=best_unit,
            best_fitness=best_fitness,
        )
    )
    record = GenerationRecord(
        generation=state.generation,
        unit_params=unit,
        fitness=fitness,
        aux=aux,
        best_fitness=best_fitness,
        best_unit=best_unit,
        mean_unit=_to_unit(es.mean, spec),
        sigma=jnp.asarray(es.std, jnp.float32),
    )
    return new_state, record


def run_generations(
    key: jax.Array,
    state: OptState,
    *,
    objective: Objective,
    spec: OptimizeSpec,
    num_generations: int,
) -> tuple[OptState, GenerationRecord]:
    """`num_generations` generation steps under `lax.scan`.

    Returns:
      `(final_state, history)`: `history` is a `GenerationRecord` with a leading generation axis.
      Identical to a Python loop of `generation_step` from the same state.
    """

    def body(s, _):
        return generation_step(key, s, objective=objective, spec=spec)

    return jax.lax.scan(body, state, None, length=num_generations)


def run_until(
    key: jax.Array,
    state: OptState,
    *,
    objective: Objective,
    spec: OptimizeSpec,
    target_fitness: float,
    max_generations: int,
) -> OptState:
    """Generation steps under `lax.while_loop` until the best fitness is <= `target_fitness` or
    `state.generation` reaches `max_generations`. The final `num_evals` counts evaluations to the
    target (the fitness of a generation's candidates is known only after the whole generation).
    """
    objective_only = lambda k, u: call_objective(objective, k, u)[0]

    def cond(s):
        return (s.best_fitness > target_fitness) & (s.generation < max_generations)

    def body(s):
        return generation_step(key, s, objective=objective_only, spec=spec)[0]

    return jax.lax.while_loop(cond, body, state)


# ---------------------------------------------------------------------------------------------
# Joint objective and Pareto front


class MinimizeResult(NamedTuple):
    """Outcome of `minimize` (arrays; device or traced).

    Attributes:
      x: (n,) the best point found, in the problem's own units, inside [lower, upper].
      fun: its objective value (float32).
      num_evals: objective evaluations (population x generations).
      num_generations: generations run (fewer than asked when `target` was reached).
      state: the final `OptState` (unit space), e.g. to continue with `run_until`.
    """

    x: jax.Array
    fun: jax.Array
    num_evals: jax.Array
    num_generations: jax.Array
    state: OptState


def minimize(
    key: jax.Array,
    fun: Callable[[jax.Array], jax.Array],
    x0: Any,
    *,
    lower: Any,
    upper: Any,
    num_generations: int = 300,
    population: int = 0,
    sigma_init: float = 0.25,
    target: float = -math.inf,
) -> MinimizeResult:
    """Minimize a user's jittable `fun(x) -> scalar` over the box [lower, upper] with the
    project's CMA-ES (validated against pycma in tests/test_optimize.py).

    The search runs in unit space: x = lower + u * (upper - lower), and CMA-ES samples are
    mapped into [0, 1] by pycma's periodic linear-quadratic transform (`bound_transform`), so
    `fun` is only ever called inside the box. Pure and un-jitted: the caller may `jax.jit` it
    (with `fun`, `num_generations` and `population` static) or `vmap` it over keys.

    Args:
      key: PRNG key (the whole run follows from it).
      fun: objective of one point, `fun(x (n,)) -> ()`; vmapped over each generation.
      x0: (n,) the start, inside the box.
      lower, upper: (n,) finite bounds with lower < upper (or scalars for every coordinate).
      num_generations: at most this many generations.
      population: candidates per generation; 0 = the CMA-ES default 4 + floor(3 ln n).
      sigma_init: initial step size as a fraction of the box (0.25: a quarter of each side).
      target: stop once the best value is <= target.

    Returns:
      `MinimizeResult`.

    Raises:
      ValueError: bounds or x0 of the wrong shape, not finite, lower >= upper, or x0 outside the
        box (checked when concrete).
    """
    x0 = jnp.asarray(x0, jnp.float32)
    if x0.ndim != 1 or x0.shape[0] < 1:
        raise ValueError(f"x0 must have shape (n,) with n >= 1, got {x0.shape}")
    lo = jnp.broadcast_to(jnp.asarray(lower, jnp.float32), x0.shape)
    hi = jnp.broadcast_to(jnp.asarray(upper, jnp.float32), x0.shape)
    concrete = [_concrete(v) for v in (lo, hi, x0)]
    if all(v is not None for v in concrete):
        lo_, hi_, x_ = concrete
        if not (np.all(np.isfinite(lo_)) and np.all(np.isfinite(hi_)) and np.all(lo_ < hi_)):
            raise ValueError(f"bounds must be finite with lower < upper, got {lo_} and {hi_}")
        if not (np.all(np.isfinite(x_)) and np.all((lo_ <= x_) & (x_ <= hi_))):
            bad = np.flatnonzero(~((lo_ <= x_) & (x_ <= hi_))).tolist()
            raise ValueError(f"x0 entries {bad} are outside the box [lower, upper]")
    spec = OptimizeSpec(
        num_generations=num_generations,
        population=population,
        sigma_init=sigma_init,
        bounds="transform",
    )
    scale = hi - lo

    def objective(_key, unit):
        return jax.vmap(fun)(lo + unit * scale).astype(jnp.float32)

    state = init_state(key, jnp.clip((x0 - lo) / scale, 0.0, 1.0), spec=spec)
    state = run_until(
        key,
        state,
        objective=objective,
        spec=spec,
        target_fitness=target,
        max_generations=num_generations,
    )
    return MinimizeResult(
        x=lo + state.best_unit * scale,
        fun=state.best_fitness,
        num_evals=state.num_evals,
        num_generations=state.generation,
        state=state,
    )


def compensation_margin(compensation_rate: jax.Array, target_rate: float) -> jax.Array:
    """Signed compensation margin `compensation_rate - target_rate` (>= 0: can compensate)."""
    return jnp.asarray(compensation_rate, jnp.float32) - jnp.float32(target_rate)


def joint_objective(
    runtime_s: jax.Array,
    compensation_rate: jax.Array,
    stress_index: jax.Array,
    sane: jax.Array,
    *,
    target_rate: float,
    spec: OptimizeSpec | None = None,
) -> jax.Array:
    """The paper's joint objective as one rankable scalar per design (lower is better).

    "The lowest vision runtime whose error the fingers compensate at the target rate, subject
    to manufacturability", written as an exact-penalty function:

        J = runtime_s / runtime_ref_s
            + penalty_weight * (max(0, target_rate - compensation_rate)   # rate shortfall
                                + max(0, -stress_index)                    # overstress
                                + (1 - sane))                              # insane geometry
            - margin_weight * max(0, compensation_rate - target_rate)     # tie-break surplus

    and `FAILED_FITNESS` where any metric is not finite. J is continuous and piecewise linear in
    the metrics: CMA-ES uses only ranks, and continuity keeps the ranking informative across the
    constraint boundary (a designs that misses the target by less ranks better; no plateau), so
    an all-infeasible first population still has a direction to move in. With the defaults
    (penalty 1e4, runtime_ref 0.1 s) one grasp in 1024 below the target costs as much as 1 s of
    runtime, i.e. feasibility dominates any realistic runtime difference. The surplus term is at
    most margin_weight * (1 - target_rate) (0.001 for the defaults): it only orders designs of
    equal runtime (finger parameters do not change the runtime) towards a safer margin.

    Args:
      runtime_s: float (...,), predicted vision runtime per pick, seconds.
      compensation_rate: float (...,), fraction in [0, 1] of grasps that end aligned under the
        design's vision error distribution.
      stress_index: float (...,), >= 0 when the finger is strong enough (e.g. 1 - sigma/limit).
      sane: bool or float (...,) in [0, 1], 1 = geometrically valid design.
      target_rate: the "can compensate" threshold (`AlignSpec.target_rate`).
      spec: weights `runtime_ref_s`, `penalty_weight`, `margin_weight` (default
        `OptimizeSpec()`).

    Returns:
      float32 (...,), the broadcast shape of the inputs.
    """
    spec = OptimizeSpec() if spec is None else spec
    runtime = jnp.asarray(runtime_s, jnp.float32) / jnp.float32(spec.runtime_ref_s)
    margin = compensation_margin(compensation_rate, target_rate)
    overstress = jax.nn.relu(-jnp.asarray(stress_index, jnp.float32))
    insanity = 1.0 - jnp.clip(jnp.asarray(sane, jnp.float32), 0.0, 1.0)
    violation = jax.nn.relu(-margin) + overstress + insanity
    value = runtime + spec.penalty_weight * violation - spec.margin_weight * jax.nn.relu(margin)
    return jnp.where(jnp.isfinite(value), value, jnp.float32(FAILED_FITNESS))


def pareto_front(
    runtime_s: np.ndarray, margin: np.ndarray, *, valid: np.ndarray | None = None
) -> np.ndarray:
    """Indices of the non-dominated designs: lower runtime and higher compensation margin (host).

    A design is dominated when another is at least as good in both and strictly better in one.
    Exact duplicates keep only their first occurrence; non-finite or `valid == False` designs
    are excluded.

    Args:
      runtime_s: (N,) vision runtime per design, seconds.
      margin: (N,) compensation margin per design (`compensation_margin`).
      valid: optional (N,) bool mask (e.g. sane and not overstressed).

    Returns:
      int64 (K,) indices into the inputs, sorted by increasing runtime (and so increasing margin).
    """
    runtime_s = np.asarray(runtime_s, np.float64).reshape(-1)
    margin = np.asarray(margin, np.float64).reshape(-1)
    if runtime_s.shape != margin.shape:
        raise ValueError(f"runtime_s {runtime_s.shape} and margin {margin.shape} differ in shape")
    keep = np.isfinite(runtime_s) & np.isfinite(margin)
    if valid is not None:
        valid = np.asarray(valid, bool).reshape(-1)
        if valid.shape != runtime_s.shape:
            raise ValueError(f"valid {valid.shape} and runtime_s {runtime_s.shape} differ in shape")
        keep &= valid
    idx = np.flatnonzero(keep)
    # Sort by runtime, then by margin descending, then by index (stable duplicates).
    order = idx[np.lexsort((idx, -margin[idx], runtime_s[idx]))]
    front = []
    best_margin = -np.inf
    for i in order:
        if margin[i] > best_margin:
            front.append(i)
            best_margin = margin[i]
    return np.asarray(front, np.int64)


# ---------------------------------------------------------------------------------------------
# Checkpoints (host side)


def _leaves_with_names(tree) -> tuple[list[str], list[np.ndarray]]:
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return [jax.tree_util.keystr(p) for p, _ in flat], [np.asarray(v) for _, v in flat]


def save_checkpoint(
    path: str | Path,
    state: OptState,
    history: Sequence[GenerationRecord],
    *,
    meta: dict[str, Any] | None = None,
) -> None:
    """Save state, generation counter, history and `meta` (JSON-able) to one .npz, atomically.

    Args:
      path: the checkpoint file (written via a temp file + rename: a crash mid-write leaves the
        previous checkpoint intact).
      state: `OptState` (device or host arrays).
      history: the per-generation records so far (each with host or device arrays).
      meta: JSON-serializable description of the run (task, x0, ...), checked on resume.
    """
    names, leaves = _leaves_with_names(state)
    arrays = {f"state_{i:03d}": v for i, v in enumerate(leaves)}
    hist_names: list[str] = []
    if history:
        stacked = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *history)
        hist_names, hist_leaves = _leaves_with_names(stacked)
        arrays.update({f"history_{i:03d}": v for i, v in enumerate(hist_leaves)})
    header = {
        "format": _CHECKPOINT_FORMAT,
        "generation": int(np.asarray(state.generation)),
        "num_records": len(history),
        "state_names": names,
        "history_names": hist_names,
        "meta": meta or {},
    }
    arrays["header"] = np.asarray(json.dumps(header))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write(Path(path), buf.getvalue())


def _read_checkpoint(path: Path, *, arrays: bool = True) -> tuple[dict[str, Any], dict]:
    """(header, arrays) of a checkpoint; InputError naming the file and the problem (unreadable,
    foreign, truncated or corrupted, another format)."""
    out = load_npz(path, "checkpoint", None if arrays else ("header",))
    try:
        header = json.loads(str(out.pop("header")))
    except (KeyError, ValueError) as e:
        raise InputError(f"checkpoint {path} has an unreadable header ({e})") from None
    if not isinstance(header, dict) or header.get("format") != _CHECKPOINT_FORMAT:
        fmt = header.get("format") if isinstance(header, dict) else None
        raise InputError(
            f"checkpoint {path} has format {fmt!r}, expected {_CHECKPOINT_FORMAT}: not a "
            "checkpoint of this mjxgrip version"
        )
    for name, kind in (("state_names", list), ("history_names", list), ("num_records", int)):
        if not isinstance(header.get(name), kind):
            raise InputError(f"checkpoint {path} has a corrupted header (its {name!r})")
    return header, out


def load_checkpoint(
    path: str | Path, *, state_template: OptState, record_template: GenerationRecord | None = None
) -> tuple[OptState, list[GenerationRecord], dict[str, Any]]:
    """Load a checkpoint written by `save_checkpoint`.

    Args:
      path: the .npz file.
      state_template: an `OptState` (or its `jax.eval_shape`) of the same run: gives the pytree
        structure, shapes and dtypes that the stored arrays must match.
      record_template: a `GenerationRecord` (or its shape) of one generation, needed when the
        checkpoint holds history.

    Returns:
      `(state, history, meta)`: state as jax arrays (same avals as a fresh state), history as a
      list of records of NumPy arrays, and the stored meta dict.

    Raises:
      InputError (a ValueError): unreadable, foreign or corrupted file, other format, or
        arrays that do not match the templates.
    """
    path = Path(path)
    header, arrays = _read_checkpoint(path)

    def rebuild(template, prefix, names, lead):
        t_names, t_leaves = zip(
            *(
                (jax.tree_util.keystr(p), v)
                for p, v in jax.tree_util.tree_flatten_with_path(template)[0]
            ),
            strict=True,
        )
        if list(t_names) != list(names):
            raise InputError(
                f"checkpoint {path}: {prefix} fields {names} != expected {list(t_names)}"
            )
        out = []
        for i, (name, t) in enumerate(zip(t_names, t_leaves, strict=True)):
            if f"{prefix}_{i:03d}" not in arrays:
                raise InputError(f"checkpoint {path}: {prefix}{name} is missing")
            v = arrays[f"{prefix}_{i:03d}"]
            want = (*lead, *np.shape(t))
            if v.shape != want or v.dtype != np.dtype(t.dtype):
                raise InputError(
                    f"checkpoint {path}: {prefix}{name} is {v.dtype}{list(v.shape)}, expected "
                    f"{np.dtype(t.dtype)}{list(want)}"
                )
            out.append(v)
        return jax.tree_util.tree_unflatten(jax.tree.structure(template), out)

    state = rebuild(state_template, "state", header["state_names"], ())
    state = jax.tree.map(jnp.asarray, state)
    history: list[GenerationRecord] = []
    n = header["num_records"]
    if n:
        if record_template is None:
            raise InputError(f"checkpoint {path} holds history: pass record_template")
        stacked = rebuild(record_template, "history", header["history_names"], (n,))
        history = [jax.tree.map(lambda x, i=i: x[i], stacked) for i in range(n)]
    return state, history, header.get("meta", {})


# ---------------------------------------------------------------------------------------------
# Run records (host side)


def _to_host(tree):
    return jax.tree.map(np.asarray, tree)


def jsonable(x):
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray | np.generic | jax.Array):
        return jsonable(np.asarray(x).tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None  # JSON has no inf/NaN
    return x


def _path_name(path) -> str:
    parts = []
    for k in path:
        for attr in ("key", "name", "idx"):  # DictKey, GetAttrKey, SequenceKey
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
    return ".".join(parts)


def aux_dict(aux) -> dict[str, np.ndarray]:
    """Flat `{dotted name: host array}` view of an aux pytree (dict, NamedTuple, dataclass)."""
    flat = jax.tree_util.tree_flatten_with_path(aux)[0]
    return {_path_name(p): np.asarray(v) for p, v in flat}


def run_meta(task: TaskSpec, x0: np.ndarray, param_names) -> dict[str, Any]:
    """What identifies a run in its checkpoint (`check_resumable`): the resolved task less the
    generation budget, the initial design `x0` (unit space) and the parameter names."""
    config = task_to_dict(task)
    # A run may be extended: the generation budget is not part of the run's identity.
    config["optimize"] = {k: v for k, v in config["optimize"].items() if k != "num_generations"}
    return {"config": config, "x0": x0.tolist(), "param_names": list(param_names)}


def _differences(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted names where two JSON-like trees differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _differences(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".").removeprefix("config.")]


def checkpoint_differences(path: Path, meta: dict[str, Any]) -> list[str]:
    """Where the run that wrote the checkpoint at `path` differs from `meta` (`run_meta`'s):
    dotted names; [] for the same task, x0 and parameter names."""
    stored = _read_checkpoint(path, arrays=False)[0].get("meta", {})
    return [] if stored == meta else _differences(stored, meta)


def check_resumable(path: Path, meta: dict[str, Any]) -> None:
    """Raise unless the checkpoint at `path` is readable and comes from the run `meta`
    describes (`run_meta`): InputError for an unreadable, foreign or corrupted file,
    ConfigError naming the differing keys for another run's."""
    if diff := checkpoint_differences(path, meta):
        raise ConfigError(
            f"checkpoint {path} was written by a different run (differs in {diff}); "
            "remove it or run without --resume"
        )


def pareto_entries(history, target_rate) -> tuple[list[dict[str, Any]], dict[str, np.ndarray]]:
    if not history:
        return [], {}
    aux = [aux_dict(r.aux) for r in history]
    if not all("runtime_s" in a and "compensation_rate" in a for a in aux):
        return [], {}
    runtime = np.concatenate([a["runtime_s"].reshape(-1) for a in aux])
    margin = np.concatenate([a["compensation_rate"].reshape(-1) for a in aux]) - target_rate
    valid = np.ones_like(runtime, bool)
    for name, ok in (("sane", lambda v: v > 0.5), ("stress_index", lambda v: v >= 0.0)):
        if all(name in a for a in aux):
            valid &= ok(np.concatenate([a[name].reshape(-1).astype(np.float64) for a in aux]))
    units = np.concatenate([r.unit_params for r in history])
    gens = np.concatenate([np.full(r.fitness.shape, int(r.generation)) for r in history])
    cands = np.concatenate([np.arange(r.fitness.shape[0]) for r in history])
    front = pareto_front(runtime, margin, valid=valid)
    entries = [
        {
            "generation": int(gens[i]),
            "candidate": int(cands[i]),
            "runtime_s": float(runtime[i]),
            "compensation_margin": float(margin[i]),
            "unit_params": units[i].tolist(),
        }
        for i in front
    ]
    return entries, {"runtime_s": runtime, "margin": margin, "valid": valid, "front": front}


@functools.lru_cache(maxsize=16)
def compiled(evaluate: Objective, spec: OptimizeSpec):
    """(generation step, single evaluation), jitted once per (objective, spec): repeated or
    resumed runs in one process, and callers re-evaluating a design, reuse the compiled code.

    `step(key, state) -> (state, GenerationRecord)`; `evaluate_once(key, unit (B, n)) ->
    (fitness (B,), aux)`.
    """
    step = jax.jit(functools.partial(generation_step, objective=evaluate, spec=spec))
    return step, jax.jit(functools.partial(call_objective, evaluate))
