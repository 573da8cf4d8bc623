"""The default task's joint optimization: task preparation, compile, seconds per CMA-ES
generation (32 designs x 1024 grasps + vision), and the projected wall time of 30 generations.

Env: MJXGRIP_BENCH_GENERATIONS (default 3 at "full") generations actually run.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path

import jax

from benchmarks.common import record
from mjxgrip import api, config, workflow

SIZES = {
    "tiny": {"preset": "smoke", "generations": 1},
    "small": {"preset": "quick", "generations": 2},
    "full": {"preset": None, "generations": 3},
}


def bench_context(size: str) -> list[dict]:
    """Task preparation stages of the default task: scene, vision table, runtime model."""
    from mjxgrip import scene, vision

    task = config.load_task(SIZES[size]["preset"])
    t0 = time.perf_counter()
    scene.build_scene(task)
    t1 = time.perf_counter()
    imgs, _ = vision.render_scene_set(jax.random.key(0), task, task.align.num_vision_scenes)
    jax.block_until_ready(imgs)
    t2 = time.perf_counter()
    table, model = api._vision_state(api._vision_key(task))
    t3 = time.perf_counter()
    return [
        record(
            "task_context",
            scene_s=t1 - t0,
            render_s=t2 - t1,
            table_and_runtime_s=t3 - t2,
            num_scenes=int(table.scores.shape[0]),
            num_fine_angles=int(table.scores.shape[1]),
            runtime_model=vision.runtime_model_to_dict(model),
        )
    ]


def bench_workflow(size: str) -> list[dict]:
    cfg = SIZES[size]
    gens = int(os.environ.get("MJXGRIP_BENCH_GENERATIONS", cfg["generations"]))
    task = config.load_task(cfg["preset"])
    full_gens = task.optimize.num_generations
    task = dataclasses.replace(
        task, optimize=dataclasses.replace(task.optimize, num_generations=gens)
    )
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        rep = workflow.run(task, Path(tmp), progress=False, preset_given=True, optimize_always=True)
        opt = json.loads((Path(tmp) / "optimization.json").read_text())
    wall = time.perf_counter() - t0
    per_gen = opt["timing"]["generation_s_this_session"]
    steady = per_gen[1:] or per_gen
    per_gen_s = sum(steady) / max(len(steady), 1) if steady else float("nan")
    prep = rep["timing_s"]["task_preparation"]
    first = per_gen[0] if per_gen else float("nan")
    projected = prep + first + (full_gens - 1) * per_gen_s
    return [
        record(
            "workflow_default",
            engine=api.resolve_engine(task),
            generations_run=gens,
            population=workflow.population(task),
            grasps_per_design=workflow.num_grasps(task),
            task_preparation_s=prep,
            first_generation_s=first,
            generation_s=per_gen_s,
            wall_s=wall,
            projected_s_for_generations=full_gens,
            projected_wall_s=projected,
            initial_compensation=rep["initial"]["metrics"]["compensation_rate"],
            final_compensation=rep["final"]["metrics"]["compensation_rate"],
            final_theta_step_deg=rep["final"]["design"]["theta_step_deg"],
        )
    ]


BENCHMARKS = {"workflow_default": bench_workflow, "task_context": bench_context}
