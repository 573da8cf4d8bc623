"""Grasp-rollout throughput: MJX (jit, vmap) at several batch sizes vs C MuJoCo on all CPU cores.

Same scene, same solver settings, same number of steps (the default task's whole
approach/close/lift/hold schedule) and the same perturbations on both engines, in one run. The
jitted MJX function returns only small per-rollout results, so timing excludes large transfers;
compile time is reported separately. Each record carries a quality checksum (success and aligned
counts of the batch, NaN count) so a speed-up that breaks the physics shows.

Flags (benchmarks.run): --impl jax|warp picks the MJX implementation (default jax);
--batches 1024,8192 overrides the MJX batch sizes, --c-batch the C batch.
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import record, time_fn
from benchmarks.suite import Options
from mjxgrip import config, geometry, grasp, scene

SIZES = {
    "tiny": {"mjx": [8], "c": 16, "repeats": 1},
    "small": {"mjx": [256, 1024], "c": 256, "repeats": 3},
    "full": {"mjx": [2048, 8192, 32768], "c": 4096, "repeats": 5},
}


def _sizes(opts: Options) -> dict:
    cfg = dict(SIZES[opts.size])
    if opts.batches:
        cfg["mjx"] = list(opts.batches)
    if opts.c_batch:
        cfg["c"] = opts.c_batch
    return cfg


def _setup(num: int, key_seed: int = 0):
    task = config.TaskSpec()
    sc = scene.build_scene(task)
    perts = np.array(
        grasp.sample_perturbations(jax.random.key(key_seed), task.perturb, num), np.float32
    )
    perts[0] = 0.0  # the nominal grasp, reference for alignment
    params = geometry.FingerParams.from_spec(task.finger)
    params = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], params)
    return task, sc, perts, params


def _quality(sc, task, snaps, stroke) -> dict:
    out = grasp.classify(sc, task, snaps, stroke)
    st = np.asarray(out.status)
    nan = int((~np.isfinite(np.asarray(snaps.qpos_hold))).any(-1).sum())
    return {
        "success": int((st == grasp.Status.SUCCESS).sum()),
        "aligned": int(np.asarray(out.aligned).sum()),
        "sim_failures": int((st == grasp.Status.SIM_FAILURE).sum()),
        "nan_rollouts": nan,
        "status_counts": np.bincount(st.ravel(), minlength=5).tolist(),
    }


def bench_c(opts: Options) -> list[dict]:
    cfg = _sizes(opts)
    task, sc, perts, params = _setup(cfg["c"])
    steps = len(grasp.control_schedule(task))
    threads = os.cpu_count() or 1
    snaps = None

    def run():
        nonlocal snaps
        snaps = grasp.simulate_c(sc, task, params, perts, num_threads=threads)

    t = time_fn(run, repeats=cfg["repeats"], warmup=1)
    n = perts.shape[0]
    return [
        record(
            "grasp_c",
            engine="c-mujoco",
            threads=threads,
            batch=n,
            steps=steps,
            rollouts_per_s=n / t["run_s_median"],
            steps_per_s=n * steps / t["run_s_median"],
            **t,
            **_quality(sc, task, snaps, params.stroke),
        )
    ]


def _bench_mjx_one(n: int, repeats: int, impl: str) -> dict:
    task, sc, perts, params = _setup(n)
    steps = len(grasp.control_schedule(task))
    mx = grasp.put_model(sc.model, impl)
    bm, axes = scene.apply_designs_mjx(mx, sc, jax.tree_util.tree_map(jnp.asarray, params))
    d0 = grasp.make_template_data(sc.model, impl, n)
    fn = jax.jit(lambda m, p: grasp.simulate_mjx(m, axes, sc, task, p, data=d0))
    pj = jnp.asarray(perts)
    result = {}

    def run():
        result["snaps"] = jax.block_until_ready(fn(bm, pj))

    t = time_fn(run, repeats=repeats, warmup=1)
    stats = jax.devices()[0].memory_stats() or {}
    snaps = jax.tree_util.tree_map(np.asarray, result["snaps"])
    print(f"  mjx batch {n}: {n / t['run_s_median']:.0f} rollouts/s", flush=True)
    return record(
        "grasp_mjx",
        engine=f"mjx-{impl}",
        batch=n,
        steps=steps,
        rollouts_per_s=n / t["run_s_median"],
        steps_per_s=n * steps / t["run_s_median"],
        peak_bytes=stats.get("peak_bytes_in_use"),
        **t,
        **_quality(sc, task, snaps, params.stroke),
    )


def bench_mjx(opts: Options) -> list[dict]:
    cfg = _sizes(opts)
    impl = opts.impl or "jax"
    return [_bench_mjx_one(n, cfg["repeats"], impl) for n in cfg["mjx"]]


def bench_ratio(opts: Options) -> list[dict]:
    """MJX vs C on the same machine in one run: the headline ratio."""
    t0 = time.time()
    c = bench_c(opts)
    m = bench_mjx(opts)
    best = max(m, key=lambda r: r["rollouts_per_s"])
    ratio = best["rollouts_per_s"] / c[0]["rollouts_per_s"]
    summary = record(
        "grasp_ratio",
        ratio_mjx_over_c=ratio,
        best_batch=best["batch"],
        mjx_engine=best["engine"],
        c_threads=c[0]["threads"],
        wall_s=time.time() - t0,
    )
    return c + m + [summary]
