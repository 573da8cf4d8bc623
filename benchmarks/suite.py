"""The benchmark suite as data: named benchmarks, the runner's flags, and what the results page
shows of each record.

Light on purpose (standard library only): `python -m benchmarks.run --list` and
`python -m benchmarks.results_page` read this table without importing JAX or MuJoCo; the runner
imports a benchmark's module only when it runs it.

A benchmark is a callable `fn(opts: Options) -> list[dict]` (records of `benchmarks.common.record`)
named by `Benchmark.target` ("module:function"). `Benchmark.flags` names the `Options` fields it
reads besides `size`; the runner refuses a flag that no selected benchmark reads.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from collections.abc import Callable
from pathlib import Path

SIZES = ("tiny", "small", "full")


@dataclasses.dataclass(frozen=True)
class Options:
    """The runner's flags, passed to every benchmark callable (None: the size's default).

    Attributes:
      size: "tiny" (CPU smoke test in seconds), "small" or "full" (the headline).
      impl: MJX implementation, "jax" or "warp" (engine_agreement: a comma list, e.g. "jax,warp").
      batches: MJX rollout batch sizes (grasp_mjx, grasp_ratio).
      c_batch: the C MuJoCo batch (grasp_c, grasp_ratio).
      scale: (designs per device, perturbations) of grasp_scale's per-device batch.
      devices: the device counts grasp_scale measures (each within this process's devices).
      templates: the template counts of vision_match (e.g. (36, 360)).
      hbm_gbs: the device's HBM bandwidth in GB/s for vision_match's traffic floor (default: a
        table by device kind).
      generations: generations of workflow_default (default: the task's; fewer projects).
      sets: `section.key=value` task overrides (workflow_default, task_context).
      keep_report: keep workflow_default's report folder here (default: a temporary folder).
      stacks: sample workflow_default's main thread every 20 ms and write its spans here.
      variants: sim_sensitivity's variants (default: all).
    """

    size: str = "full"
    impl: str | None = None
    batches: tuple[int, ...] | None = None
    c_batch: int | None = None
    scale: tuple[int, int] | None = None
    devices: tuple[int, ...] | None = None
    templates: tuple[int, ...] | None = None
    hbm_gbs: float | None = None
    generations: int | None = None
    sets: tuple[str, ...] = ()
    keep_report: str | None = None
    stacks: str | None = None
    variants: tuple[str, ...] | None = None

    def given(self) -> dict:
        """The flags set away from their defaults (size excluded), as JSON-able values."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name != "size" and v != f.default:
                out[f.name] = list(v) if isinstance(v, tuple) else v
        return out


@dataclasses.dataclass(frozen=True)
class Benchmark:
    name: str
    target: str  # "module:function", imported when the benchmark runs
    summary: str
    flags: tuple[str, ...] = ()

    def load(self) -> Callable[[Options], list[dict]]:
        module, fn = self.target.split(":")
        return getattr(importlib.import_module(module), fn)


@dataclasses.dataclass(frozen=True)
class Headline:
    """What the results page shows of a record (dotted names reach into nested dicts).

    Attributes:
      variant: fields that tell records of one benchmark apart (one row each), e.g. the batch.
      throughput: the speed figure (e.g. rollouts_per_s).
      ratio: the headline ratio (e.g. MJX over C MuJoCo rollouts/s), where there is one.
      quality: the quality check beside the speed (aligned counts, NaN count, agreement).
    """

    variant: tuple[str, ...] = ()
    throughput: str | None = None
    ratio: str | None = None
    quality: tuple[str, ...] = ()


_GRASP_QUALITY = ("success", "aligned", "sim_failures", "nan_rollouts")

BENCHMARKS: tuple[Benchmark, ...] = (
    Benchmark(
        "grasp_c",
        "benchmarks.bench_grasp:bench_c",
        "C MuJoCo grasp rollouts/s on all CPU cores (the default task's whole schedule)",
        ("c_batch",),
    ),
    Benchmark(
        "grasp_mjx",
        "benchmarks.bench_grasp:bench_mjx",
        "MJX grasp rollouts/s (jit, vmap) at several batch sizes",
        ("impl", "batches"),
    ),
    Benchmark(
        "grasp_ratio",
        "benchmarks.bench_grasp:bench_ratio",
        "MJX over C MuJoCo rollouts/s on one machine in one run (the headline ratio)",
        ("impl", "batches", "c_batch"),
    ),
    Benchmark(
        "grasp_scale",
        "benchmarks.bench_scale:bench_scale",
        "weak scaling of grasp rollouts over 1, 2, 4, ... devices (and processes)",
        ("impl", "scale", "devices"),
    ),
    Benchmark(
        "engine_agreement",
        "benchmarks.engine_agreement:bench",
        "aligned flags of MJX against C MuJoCo on four finger families x two grids",
        ("impl",),
    ),
    Benchmark(
        "sim_sensitivity",
        "benchmarks.sim_sensitivity:bench",
        "how solver caps and the grasp schedule change the outcome, on C MuJoCo",
        ("variants",),
    ),
    Benchmark(
        "optimize_step_loop",
        "benchmarks.bench_optimize:bench_step_loop",
        "CMA-ES generations/s, a Python loop of the jitted generation step (toy objective)",
    ),
    Benchmark(
        "optimize_scan",
        "benchmarks.bench_optimize:bench_scan",
        "CMA-ES generations/s, all generations in one lax.scan (toy objective)",
    ),
    Benchmark(
        "vision_match",
        "benchmarks.bench_vision:bench_match",
        "template matching per image: JAX exhaustive/pyramid against OpenCV on all cores",
        ("templates", "hbm_gbs"),
    ),
    Benchmark(
        "vision_accuracy",
        "benchmarks.bench_vision:bench_accuracy",
        "the pyramid matcher's error statistics against the exhaustive search",
    ),
    Benchmark(
        "task_context",
        "benchmarks.bench_workflow:bench_context",
        "the default task's preparation: scene, vision scenes, table and runtime model",
        ("sets",),
    ),
    Benchmark(
        "workflow_default",
        "benchmarks.bench_workflow:bench_workflow",
        "`mjxgrip run` on the default task, end to end, per stage and per generation",
        ("generations", "sets", "keep_report", "stacks"),
    ),
)

# By record name (the part before "/", e.g. "vision_match" for "vision_match/jax-pyramid").
HEADLINES: dict[str, Headline] = {
    "grasp_c": Headline(("batch",), "rollouts_per_s", None, _GRASP_QUALITY),
    "grasp_mjx": Headline(("engine", "batch"), "rollouts_per_s", None, _GRASP_QUALITY),
    "grasp_ratio": Headline(("mjx_engine",), None, "ratio_mjx_over_c", ("best_batch",)),
    "grasp_scale": Headline(
        ("scope", "devices"), "rollouts_per_s", "speedup_vs_1", (*_GRASP_QUALITY, "efficiency")
    ),
    "grasp_scale_summary": Headline((), None, None, ("speedup_vs_1", "meets_bar")),
    "engine_agreement": Headline(
        ("impls",), None, "min_identical_vs_c", ("mean_identical_vs_c", "num_grasps")
    ),
    "sim_sensitivity": Headline(
        ("variant",), None, None, ("aligned_rate", "aligned_same", "status_same")
    ),
    "optimize_step_loop": Headline((), "generations_per_s", None, ("best_fitness", "nan_count")),
    "optimize_scan": Headline((), "generations_per_s", None, ("best_fitness", "nan_count")),
    "vision_match": Headline(
        ("path", "num_templates"),
        "images_per_s",
        "speedup_vs_opencv_pyramid",
        ("quality.std_theta_deg", "quality.gross", "quality.same_as_exhaustive"),
    ),
    "vision_accuracy": Headline(
        ("num_templates",), None, "std_ratio.std_theta_rad", ("same_pose_fraction", "num_scenes")
    ),
    "task_context": Headline(
        (), None, None, ("scene_s", "render_s", "table_and_runtime_s", "num_scenes")
    ),
    "workflow_default": Headline(
        ("engine", "overrides"),
        None,
        None,
        ("generations_run", "generation_s", "projected_wall_s", "final_compensation_pooled"),
    ),
}


def by_name() -> dict[str, Benchmark]:
    return {b.name: b for b in BENCHMARKS}


def headline(record_name: str) -> Headline:
    return HEADLINES.get(record_name.split("/")[0], Headline())


def default_history() -> Path:
    """The JSONL history the runner appends to: $XDG_CACHE_HOME/mjxgrip/bench/history.jsonl
    (default ~/.cache/...), outside the repository."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "mjxgrip" / "bench" / "history.jsonl"
