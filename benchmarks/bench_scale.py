"""Grasp-rollout scaling over devices: the same per-device batch on 1, 2, 4, ... devices.

Weak scaling: every device gets `designs_per_device` finger designs x `perturbations` shared
perturbations, so the ideal speed-up on k devices is k (rollouts/s against 1 device of the same
run). The designs are sharded with `mjxgrip.parallel.shard_batch` (each device applies its own
designs to the replicated mjx.Model, rolls them out and classifies them); the jitted function
returns per-rollout status and flags only, so timing excludes large transfers. Every record
carries the quality checksum of bench_grasp (success / aligned / failure counts, NaN count).

Device counts: powers of two up to this process's local devices, plus all of them
(`--devices 1,2,4` overrides). With several processes (`srun`, `mpirun`, or
JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID) each process first measures its own
local devices, then all processes measure the global mesh together; process 0 returns every
process's records (host, device and process index in each), so `benchmarks.run` writes one
JSONL file. Batch scripts: benchmarks/slurm/.

Flags (benchmarks.run): --scale DESIGNS_PER_DEVICE,PERTURBATIONS overrides the per-device batch;
--impl jax|warp the MJX implementation. "tiny" runs the short test schedule on CPU
(XLA_FLAGS=--xla_force_host_platform_device_count=2 gives it two devices).
"""

from __future__ import annotations

import dataclasses
import platform

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import record, time_fn
from benchmarks.suite import Options
from mjxgrip import config, geometry, grasp, parallel, scene

SIZES = {
    "tiny": {"designs_per_device": 2, "perturbations": 2, "repeats": 1, "short": True},
    "small": {"designs_per_device": 8, "perturbations": 128, "repeats": 3, "short": False},
    "full": {"designs_per_device": 32, "perturbations": 512, "repeats": 5, "short": False},
}


def _sizes(opts: Options) -> dict:
    cfg = dict(SIZES[opts.size])
    if opts.scale:
        cfg["designs_per_device"], cfg["perturbations"] = opts.scale
    return cfg


def _counts(num_local: int, given: tuple[int, ...] | None = None) -> list[int]:
    if given:
        bad = [c for c in given if not 1 <= c <= num_local]
        if bad:
            raise ValueError(f"--devices has {bad}: allowed [1, {num_local}] local devices")
        return sorted(set(given))
    counts = {num_local}
    k = 1
    while k < num_local:
        counts.add(k)
        k *= 2
    return sorted(counts)


def _task(short: bool) -> config.TaskSpec:
    if not short:
        return config.TaskSpec()
    sim = config.SimSpec(close_s=0.2, lift_s=0.08, hold_s=0.02, lift_mm=6.0)
    return config.TaskSpec(sim=sim)


def _designs(task: config.TaskSpec, num: int) -> geometry.FingerParams:
    """`num` V-groove designs, groove depth spread over [0, 5] mm (flat to deep)."""
    ps = [
        geometry.FingerParams.from_spec(dataclasses.replace(task.finger, cutdepth_mm=float(c)))
        for c in np.linspace(0.0, 5.0, num)
    ]
    return jax.tree_util.tree_map(lambda *x: np.stack([np.asarray(v) for v in x]), *ps)


def _measure(mesh, sc, task, mx, impl, cfg, scope: str) -> dict:
    n = int(mesh.devices.size)
    num_designs = n * cfg["designs_per_device"]
    num_perts = cfg["perturbations"]
    perts = np.array(
        grasp.sample_perturbations(jax.random.key(0), task.perturb, num_perts), np.float32
    )
    perts[0] = 0.0  # the nominal grasp, reference for alignment
    params = _designs(task, num_designs)
    d0 = grasp.make_template_data(mx, impl, cfg["designs_per_device"] * num_perts)

    def local(m, p, q, d):
        bm, axes = scene.apply_designs_mjx(m, sc, p)
        snaps = grasp.simulate_mjx(bm, axes, sc, task, q, data=d)
        out = grasp.classify(sc, task, snaps, p.stroke)
        nan = ~jnp.all(jnp.isfinite(snaps.qpos_hold), -1)
        return out.status, out.aligned, nan

    fn = jax.jit(parallel.shard_batch(local, mesh, in_axes=(None, 0, None, None)))
    args = parallel.replicate((mx, params, perts, d0), mesh)
    result = {}

    def run():
        result["out"] = jax.block_until_ready(fn(*args))

    t = time_fn(run, repeats=cfg["repeats"], warmup=1)
    status, aligned, nan = parallel.to_host(result["out"])
    local_devs = [d for d in mesh.devices.flat if d.process_index == jax.process_index()]
    peaks = [(d.memory_stats() or {}).get("peak_bytes_in_use") for d in local_devs]
    rollouts = num_designs * num_perts
    steps = len(grasp.control_schedule(task))
    return {
        "scope": scope,
        "devices": n,
        "device_ids": [int(d.id) for d in mesh.devices.flat],
        "designs": num_designs,
        "designs_per_device": cfg["designs_per_device"],
        "perturbations": num_perts,
        "rollouts": rollouts,
        "steps": steps,
        "rollouts_per_s": rollouts / t["run_s_median"],
        "steps_per_s": rollouts * steps / t["run_s_median"],
        "peak_bytes": max((p for p in peaks if p is not None), default=None),
        **t,
        "success": int((status == grasp.Status.SUCCESS).sum()),
        "aligned": int(aligned.sum()),
        "sim_failures": int((status == grasp.Status.SIM_FAILURE).sum()),
        "nan_rollouts": int(nan.sum()),
        "status_counts": np.bincount(status.ravel(), minlength=5).tolist(),
    }


def bench_scale(opts: Options) -> list[dict]:
    size = opts.size
    info = parallel.initialize_distributed()
    cfg = _sizes(opts)
    impl = opts.impl or "jax"
    task = _task(cfg["short"])
    sc = scene.build_scene(task)
    # put_model's default device is jax.devices()[0], which belongs to process 0
    mx = grasp.put_model(sc.model, impl, device=jax.local_devices()[0])
    where = {
        "engine": f"mjx-{impl}",
        "num_processes": jax.process_count(),
        "process_index": jax.process_index(),
        "host": platform.node(),
        "local_device_count": jax.local_device_count(),
        "cluster": info.source,
        "size": size,
    }
    runs = []
    for k in _counts(jax.local_device_count(), opts.devices):
        # this process's own first k devices (all of them with one process)
        mesh = jax.sharding.Mesh(np.array(jax.local_devices()[:k]), (parallel.BATCH_AXIS,))
        runs.append(_measure(mesh, sc, task, mx, impl, cfg, "local"))
        print(f"  {k} device(s): {runs[-1]['rollouts_per_s']:.0f} rollouts/s", flush=True)
    if jax.process_count() > 1:
        runs.append(_measure(parallel.device_mesh("auto"), sc, task, mx, impl, cfg, "global"))
        print(f"  all {jax.device_count()} devices: {runs[-1]['rollouts_per_s']:.0f}", flush=True)
    base = runs[0]["rollouts_per_s"]
    recs = []
    for r in runs:
        speedup = r["rollouts_per_s"] / base
        recs.append(
            record(
                "grasp_scale",
                **where,
                **r,
                speedup_vs_1=speedup,
                efficiency=speedup / r["devices"],
            )
        )
    # "4" = 4 local devices, "8g" = the global mesh of 8 devices over all processes
    speedups = {
        str(r["devices"]) + ("" if r["scope"] == "local" else "g"): r["speedup_vs_1"] for r in recs
    }
    bar = {"2": 1.8, "4": 3.5}  # issue 5: >= 1.8x on 2 GPUs, >= 3.5x on 4
    recs.append(
        record(
            "grasp_scale_summary",
            **where,
            per_device_batch=[cfg["designs_per_device"], cfg["perturbations"]],
            speedup_vs_1=speedups,
            meets_bar={k: speedups[k] >= v for k, v in bar.items() if k in speedups},
        )
    )
    everything = parallel.gather_records(recs)
    return everything if parallel.is_primary() else []
