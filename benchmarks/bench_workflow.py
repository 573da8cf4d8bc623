"""The default task's joint optimization, end to end: `pipeline.run` (what `mjxgrip run default`
does) timed from the task's preparation to the written report, with each generation's seconds
(32 designs x 1024 grasps + vision at "full") printed as it finishes.

Flags (benchmarks.run): --generations N: generations to run (default: the task's 30 at "full";
fewer gives a projection to the task's count). --set section.key=value (repeatable): task
overrides (e.g. --set engine.impl=jax). --keep-report DIR: keep the run's report folder there
(default: a temporary folder). --stacks FILE: sample the main thread's stack every 20 ms and
write where its time went, as spans of the same innermost mjxgrip call, to that file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import jax

from benchmarks.common import record
from benchmarks.suite import Options
from mjxgrip import api, config, pipeline, workflow

SIZES = {
    "tiny": {"preset": "smoke", "generations": 1},
    "small": {"preset": "quick", "generations": 2},
    "full": {"preset": None, "generations": None},
}


def _task(opts: Options) -> config.TaskSpec:
    return config.load_task(SIZES[opts.size]["preset"], list(opts.sets))


def bench_context(opts: Options) -> list[dict]:
    """Task preparation stages of the default task: scene, vision table, runtime model."""
    from mjxgrip import scene, vision

    task = _task(opts)
    t0 = time.perf_counter()
    scene.build_scene(task)
    t1 = time.perf_counter()
    imgs, _ = vision.render_scene_set(jax.random.key(0), task, task.align.num_vision_scenes)
    jax.block_until_ready(imgs)
    t2 = time.perf_counter()
    table, model, _ = api.vision_state_for(api.vision_key(task))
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


# JAX's durations of a jit's stages: its trace to a jaxpr, the jaxpr's lowering to MLIR (where
# MJX-Warp's FFI calls are set up), the XLA compile
_STAGES = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "compile",
}


@contextlib.contextmanager
def _watch_compiles(t0: float):
    """Record every trace, lowering and XLA compile in the block (seconds, when it ended since
    t0, on which thread; a main-thread compile for the default device, i.e. not host work under
    `jax.default_device`, also with its name) and every persistent-cache hit, printed as they
    happen (those of 0.3 s or more); yields the list of records."""
    import threading

    from jax import monitoring

    seen: list[dict] = []

    def on_duration(event, duration, fun_name="", **_):
        stage = _STAGES.get(event)
        if stage is None:
            return
        at = time.perf_counter() - t0
        thread = threading.current_thread().name
        seen.append({f"{stage}_s": duration, "at_s": at, "thread": thread})
        main = threading.current_thread() is threading.main_thread()
        if stage == "compile" and main and jax.config.jax_default_device is None:
            seen[-1]["device_compile"] = fun_name
        if duration >= 0.3:
            print(f"  [{stage} {duration:.1f} s, done at {at:.1f} s, {thread}]", flush=True)

    def on_event(event, **_):
        if event == "/jax/compilation_cache/cache_hits":
            seen.append({"cache_hit": True, "at_s": time.perf_counter() - t0})

    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(on_event)
    try:
        yield seen
    finally:
        monitoring.unregister_event_duration_listener(on_duration)
        monitoring.unregister_event_listener(on_event)


def _frame_keys(frame) -> tuple[str, str]:
    """The main thread's place, coarse and fine: the chain of its innermost mjxgrip calls
    (function names; with line numbers and the innermost call of any code below them)."""
    names, lines, leaf = [], [], None
    while frame is not None:
        code = frame.f_code
        here = f"{Path(code.co_filename).stem}.{code.co_name}"
        if leaf is None:
            leaf = f"{here}:{frame.f_lineno}"
        if "/mjxgrip/" in code.co_filename:
            names.append(here)
            lines.append(f"{here}:{frame.f_lineno}")
        frame = frame.f_back
    return " < ".join(names[:3]), " < ".join(lines[:4]) + f" | {leaf}"


@contextlib.contextmanager
def _sample_stacks(path: str | None, t0: float, every_s: float = 0.02):
    """With a path: sample the main thread's stack every `every_s` in a daemon thread, and at the
    end write the spans of consecutive samples at one coarse place (`_frame_keys`) of 0.1 s or
    more, as `start_s duration_s place` lines, then the fine places' totals."""
    import threading

    if not path:
        yield
        return
    main, samples, stop = threading.main_thread().ident, [], threading.Event()

    def sample():
        while not stop.wait(every_s):
            frame = sys._current_frames().get(main)
            samples.append((time.perf_counter() - t0, *_frame_keys(frame)))

    thread = threading.Thread(target=sample, name="mjxgrip-stack-sampler", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        spans, totals = [], {}
        for t, coarse, fine in samples:
            if spans and spans[-1][2] == coarse:
                spans[-1][1] = t
            else:
                spans.append([t, t, coarse])
            totals[fine] = totals.get(fine, 0.0) + every_s
        with open(path, "w") as f:
            for a, b, place in spans:
                if b - a + every_s >= 0.1:
                    f.write(f"{a:8.2f} {b - a + every_s:7.2f}  {place}\n")
            f.write("\n# totals (s)\n")
            for place, tot in sorted(totals.items(), key=lambda kv: -kv[1])[:80]:
                f.write(f"{tot:8.2f}  {place}\n")


class _Stamped:
    """A text stream that starts each line with the seconds since t0 (Warp's module loads and
    the compile records then show when they happened)."""

    def __init__(self, stream, t0: float):
        self._stream, self._t0, self._bol = stream, t0, True

    def write(self, text: str) -> int:
        out = []
        for piece in text.splitlines(keepends=True):
            if self._bol:
                out.append(f"[{time.perf_counter() - self._t0:7.2f}] ")
            out.append(piece)
            self._bol = piece.endswith("\n")
        return self._stream.write("".join(out))

    def __getattr__(self, name):
        return getattr(self._stream, name)


def bench_workflow(opts: Options) -> list[dict]:
    # the task preparation's parts (vision table, runtime model) are logged at INFO
    logging.basicConfig(format="%(name)s: %(message)s")
    logging.getLogger("mjxgrip").setLevel(logging.INFO)
    from mjxgrip.cache import enable_compilation_cache

    # as `mjxgrip run` does; off unless MJXGRIP_CACHE_DIR names a folder (benchmarks/run.py)
    xla_cache = enable_compilation_cache()
    task = _task(opts)
    full_gens = task.optimize.num_generations
    gens = int(opts.generations or SIZES[opts.size]["generations"] or full_gens)
    task = dataclasses.replace(
        task, optimize=dataclasses.replace(task.optimize, num_generations=gens)
    )
    t0 = time.perf_counter()
    last = [t0]

    def on_generation(gen, rec):
        now = time.perf_counter()
        what = "s since the start" if gen == 0 else "s"
        print(
            f"  generation {gen + 1}/{gens}: {now - last[0]:.2f} {what} (at {now - t0:.1f} s), "
            f"best {float(rec.best_fitness):.4g}",
            flush=True,
        )
        last[0] = now

    keep = opts.keep_report  # keep the report folder there
    stamped = contextlib.redirect_stdout(_Stamped(sys.stdout, t0))
    stacks = _sample_stacks(opts.stacks, t0)
    with tempfile.TemporaryDirectory() as tmp, _watch_compiles(t0) as compiles, stamped, stacks:
        folder = Path(keep or tmp)
        rep = pipeline.run(
            task,
            folder,
            progress=False,
            preset_given=True,
            optimize_always=True,
            on_generation=on_generation,
        )
        opt = json.loads((folder / "optimization.json").read_text())
    wall = time.perf_counter() - t0
    per_gen = opt["timing"]["generation_s_this_session"]
    steady = per_gen[1:] or per_gen
    per_gen_s = sum(steady) / max(len(steady), 1) if steady else float("nan")
    timing = rep["timing_s"]
    first = per_gen[0] if per_gen else float("nan")
    # before the first generation: preparation, the initial evaluation and its compile
    before = timing["optimization"] - sum(per_gen)
    after = timing["reselection"] + timing["final_evaluation"] + timing["figures_and_report"]
    projected = timing["task_preparation"] + before + first + (full_gens - 1) * per_gen_s + after
    return [
        record(
            "workflow_default",
            engine=api.engine_label(task),
            overrides=";".join(opts.sets),
            generations_run=gens,
            population=workflow.population(task),
            grasps_per_design=workflow.num_grasps(task),
            rollouts=gens * workflow.population(task) * workflow.num_grasps(task),
            task_preparation_s=timing["task_preparation"],
            initial_evaluation_s=before,
            first_generation_s=first,
            generation_s=per_gen_s,
            reselection_s=timing["reselection"],
            final_evaluation_s=timing["final_evaluation"],
            figures_and_report_s=timing["figures_and_report"],
            figures_parts_s={
                k: v
                for k, v in timing.items()
                if k.startswith("figures_") and k != "figures_and_report"
            },
            wall_s=wall,
            projected_s_for_generations=full_gens,
            projected_wall_s=projected if gens != full_gens else wall,
            initial_compensation=rep["initial"]["metrics"]["compensation_rate"],
            final_compensation=rep["final"]["metrics"]["compensation_rate"],
            final_compensation_pooled=rep["final"]["compensation_rate_pooled"],
            final_compensation_grasps=rep["final"]["compensation_grasps_pooled"],
            final_theta_step_deg=rep["final"]["design"]["theta_step_deg"],
            decision=rep["decision"],
            vision_state=rep["vision_state"]["source"],
            runtime_model=rep["vision_state"]["runtime_model"],
            xla_cache=str(xla_cache) if xla_cache else None,
            compile_s_total=sum(c.get("compile_s", 0.0) for c in compiles),
            trace_s_total=sum(c.get("trace_s", 0.0) for c in compiles),
            lower_s_total=sum(c.get("lower_s", 0.0) for c in compiles),
            compiles=[
                c
                for c in compiles
                if c.get("cache_hit") or max(c.get(f"{s}_s", 0.0) for s in _STAGES.values()) >= 0.3
            ],
            xla_cache_hits=sum(1 for c in compiles if c.get("cache_hit")),
            # eager device operations and programs compiled on the main thread (none expected:
            # tests/test_api.py::test_workflow_compiles_nothing_for_the_device_on_its_main_thread)
            main_thread_device_compiles=[
                c["device_compile"] for c in compiles if "device_compile" in c
            ],
        )
    ]
