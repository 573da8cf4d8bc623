"""The default task's three workflow programs (initial evaluation, generation step, the
re-selection's batch): lowering and XLA compile seconds, first with XLA's GPU autotuning off
(`xla_gpu_autotune_level=0`), then with the default (autotuning fills an in-process cache, so
the default runs second). No persistent XLA cache."""

import sys
import time

import jax
import jax.numpy as jnp

from mjxgrip import api, config, optimize, workflow

task = config.load_task(None, [])
t = time.perf_counter()
api.task_context(task)
print(f"context {time.perf_counter() - t:.1f} s, backend {jax.default_backend()}", flush=True)
obj = workflow.JointObjective(task)
step, evaluate_once = optimize.compiled(obj, task.optimize)
x0 = workflow.design_to_unit(api.initial_design(task), task)
key = jax.random.key(task.optimize.seed)
state = optimize.init_state(key, x0, spec=task.optimize)
progs = {
    "initial_evaluation": lambda: evaluate_once.lower(
        optimize.generation_keys(key, 0)[1], jnp.asarray(x0)[None, :]
    ),
    "generation_step": lambda: step.lower(key, state),
    "reselect_draws": lambda: workflow.lower_draws(task),
}
only = sys.argv[1:]
for name, fn in progs.items():
    if only and name not in only:
        continue
    t = time.perf_counter()
    low = fn()
    lower_s = time.perf_counter() - t
    n_dot = low.as_text().count("dot_general")
    for label, opts in (("autotune0", {"xla_gpu_autotune_level": 0}), ("default", None)):
        t = time.perf_counter()
        low.compile(compiler_options=opts)
        print(
            f"{name}: lower {lower_s:.2f} s, dot_general {n_dot}, compile[{label}] "
            f"{time.perf_counter() - t:.2f} s",
            flush=True,
        )
