"""Optimizer overhead: CMA-ES generations per second on a toy objective (no physics, no vision).

Two ways of running generations are timed, because the workflow uses the first and batch
studies the second:

- `optimize_step_loop`: a Python loop of the jitted `generation_step` (one dispatch and one host
  transfer of the record per generation, as `pipeline.optimize_task` does with its checkpoints);
- `optimize_scan`: `run_generations`, all generations in one `lax.scan`.

The toy objective is a noisy ill-conditioned quadratic in [0, 1]^n with one noise draw per
generation (common random numbers), so the measured time is the optimizer's own cost: ask
(eigendecomposition of C, sampling), bound transform, tell. Quality figure: the final best
fitness on a fixed key (NaN count alongside).
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import record, time_fn
from benchmarks.suite import Options
from mjxgrip import optimize as mo
from mjxgrip.config import OptimizeSpec

# size -> (num_dims, population, num_generations)
SIZES = {"tiny": (8, 16, 20), "small": (16, 32, 200), "full": (24, 64, 1000)}


def _toy(key, unit):
    n = unit.shape[-1]
    scale = 10.0 ** (3.0 * jnp.arange(n) / max(n - 1, 1))  # condition 1e6
    noise = 1e-6 * jax.random.normal(key, ())
    f = jnp.sum(scale * (unit - 0.37) ** 2, axis=-1) + noise
    return f, {"f": f}


def _setup(size: str):
    num_dims, population, num_generations = SIZES[size]
    spec = OptimizeSpec(population=population, sigma_init=0.25, num_generations=num_generations)
    key = jax.random.key(0)
    state = mo.init_state(key, jnp.full((num_dims,), 0.8), spec=spec)
    spec_dict = {"num_dims": num_dims, "population": population, "generations": num_generations}
    return spec, key, state, spec_dict


def _record(name: str, size: str, spec, spec_dict: dict, timing: dict, best: float) -> dict:
    return record(
        name,
        size=size,
        spec=spec_dict,
        **timing,
        generations_per_s=spec.num_generations / timing["run_s_median"],
        evals_per_s=spec.num_generations * spec.population / timing["run_s_median"],
        best_fitness=best,
        nan_count=int(np.isnan(best)),
    )


def bench_step_loop(opts: Options) -> list[dict]:
    size = opts.size
    spec, key, state0, spec_dict = _setup(size)
    step = jax.jit(functools.partial(mo.generation_step, objective=_toy, spec=spec))
    out = {}

    def run():
        state = state0
        for _ in range(spec.num_generations):
            state, rec = step(key, state)
            jax.tree.map(np.asarray, rec)  # the workflow fetches each record to the host
        out["state"] = state
        return state

    t0 = time.perf_counter()
    jax.block_until_ready(step(key, state0))
    compile_s = time.perf_counter() - t0
    timing = time_fn(run, repeats=5, warmup=1)
    timing["compile_s"] = compile_s  # the first `run` included only cached dispatches
    best = float(out["state"].best_fitness)
    return [_record("optimize_step_loop", size, spec, spec_dict, timing, best)]


def bench_scan(opts: Options) -> list[dict]:
    size = opts.size
    spec, key, state0, spec_dict = _setup(size)
    run_scan = jax.jit(
        functools.partial(
            mo.run_generations, objective=_toy, spec=spec, num_generations=spec.num_generations
        )
    )
    # Return a scalar only, so timing excludes the transfer of the stacked history.
    best_fn = jax.jit(lambda k, s: run_scan(k, s)[0].best_fitness)
    timing = time_fn(lambda: best_fn(key, state0).block_until_ready(), repeats=5, warmup=1)
    best = float(best_fn(key, state0))
    return [_record("optimize_scan", size, spec, spec_dict, timing, best)]
