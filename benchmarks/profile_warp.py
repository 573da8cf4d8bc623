"""Where MuJoCo Warp spends a grasp rollout, and what the solver and collision settings cost.

Runs the default task's scene natively on MuJoCo Warp (no JAX in the loop): one step is a CUDA
graph, the control table is copied in per step, and the phase-end states are kept as the library
keeps them. Two parts:

- `trace`: MuJoCo Warp's event trace (GPU time per function) over the close phase. Tracing
  runs the step without its CUDA graph and its solver loop from the host, so the absolute
  times are several times the graph's; the shares are what it is for.
- `kernels`: GPU time per kernel (Warp's CUDA activity timing) over steps of the close, lift
  and hold phases, launched without the CUDA graph (the solver loop then stops on the host once
  every world has converged, as the graph's conditional does). Kernel times are GPU times, so
  they add up to the graph's step time less its launch gaps.
- `variants`: the whole schedule per setting, steps/s and the outcome of every rollout against
  the baseline (aligned and success flags that agree, per world), with the peak contacts per
  world and constraint rows seen at the phase ends. A setting is a compiled-model option
  (`opt.NAME`), a MuJoCo Warp option, a MuJoCo Warp launch block size (`block_dim.NAME`) or a
  buffer size.

Usage: python -m benchmarks.profile_warp [--worlds N] [--parts trace,kernels,variants]
       [--variants A;B]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # leave the GPU to Warp


def _setup(worlds: int):
    from benchmarks.bench_grasp import _setup as grasp_setup
    from mjxgrip import grasp

    task, sc, perts, params = grasp_setup(worlds)
    qpos0 = np.asarray(grasp.initial_qpos(sc, perts), np.float32)
    return task, sc, qpos0, np.asarray(params.stroke)


def _variant_model(sc, variant: dict):
    import copy

    import mujoco

    from benchmarks.common import apply_model_options

    m = copy.deepcopy(sc.model)
    apply_model_options(m, variant)
    for key, val in variant.items():
        if key == "no_chamfer" and val:
            for side in sc.finger_geom_ids:
                for g in side:
                    if "chamfer" in mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g):
                        m.geom_contype[g] = 0
                        m.geom_conaffinity[g] = 0
    return m


def _run(
    mjw, wp, m, task, qpos0, *, warp_opts=None, trace_steps=None, kernel_steps=None, sizes=None
):
    """The whole schedule on len(qpos0) worlds.

    Returns:
      (seconds, phase-end qpos list, final qvel, final time, event trace or per-kernel GPU ms
      (name -> [total ms, launches]) or None, peaks).
    """
    from mjxgrip import grasp

    n = qpos0.shape[0]
    mw = mjw.put_model(m)
    mw.opt.warn_overflow = int(mw.opt.warn_overflow & grasp.warp_warn_mask())
    for key, val in (warp_opts or {}).items():
        if key.startswith("block_dim."):
            setattr(mw.block_dim, key[len("block_dim.") :], val)
        else:
            setattr(mw.opt, key, val)
    sizes = sizes or {}
    per_world = sizes.get("contacts_per_world", grasp.WARP_CONTACTS_PER_WORLD)
    njmax = sizes.get("njmax", grasp.WARP_NJMAX)
    d = mjw.make_data(m, nworld=n, naconmax=per_world * n, njmax=njmax)
    wp.copy(d.qpos, wp.array(qpos0, dtype=float))
    ctrl = grasp.control_schedule(task)
    ctrl_dev = wp.array(
        np.ascontiguousarray(np.broadcast_to(ctrl[:, None], (ctrl.shape[0], n, ctrl.shape[1]))),
        dtype=float,
    )
    ends = grasp.phase_ends(task)
    snaps = []
    peaks: dict = {}
    trace = None
    use_graph = wp.get_device().is_cuda
    if use_graph:
        wp.copy(d.ctrl, ctrl_dev[0])
        with wp.ScopedCapture() as cap:
            mjw.step(mw, d)
        # the capture ran nothing; start again from the initial state
        wp.copy(d.qpos, wp.array(qpos0, dtype=float))
        d.qvel.zero_()
        d.time.zero_()
    wp.synchronize()
    t0 = time.perf_counter()
    for t in range(ctrl.shape[0]):
        wp.copy(d.ctrl, ctrl_dev[t])
        if trace_steps is not None and t in trace_steps:
            from mujoco.mjx.third_party.mujoco_warp._src import warp_util

            with warp_util.EventTracer() as tracer:
                mjw.step(mw, d)
                wp.synchronize()
                tr = tracer.trace()
            trace = tr if trace is None else warp_util._merge(trace, tr)
        elif kernel_steps is not None and t in kernel_steps:
            wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_KERNEL_BUILTIN)
            mjw.step(mw, d)
            trace = trace if trace is not None else {}
            for r in wp.timing_end():
                tot = trace.setdefault(r.name, [0.0, 0])
                tot[0] += r.elapsed
                tot[1] += 1
        elif use_graph:
            wp.capture_launch(cap.graph)
        else:
            mjw.step(mw, d)
        if t in ends:
            snaps.append(d.qpos.numpy().copy())
            # buffer use at the phase ends (three host reads inside the timed loop)
            peaks["max_nacon_per_world"] = max(
                peaks.get("max_nacon_per_world", 0), float(d.nacon.numpy()[0]) / n
            )
            peaks["max_nefc"] = max(peaks.get("max_nefc", 0), int(d.nefc.numpy().max()))
    wp.synchronize()
    secs = time.perf_counter() - t0
    return secs, snaps, d.qvel.numpy(), d.time.numpy(), trace, peaks


def _outcomes(sc, task, stroke, snaps, qvel, tm):
    from mjxgrip import grasp

    s = grasp.Snapshots(*(x[None] for x in snaps), qvel[None], tm[None])
    out = grasp.classify(sc, task, s, stroke)
    return np.asarray(out.aligned)[0], np.asarray(out.status)[0]


def _flatten(trace: dict, prefix: str = "", out: dict | None = None) -> dict:
    out = {} if out is None else out
    for k, (events, sub) in trace.items():
        name = f"{prefix}/{k}" if prefix else k
        out[name] = out.get(name, 0.0) + float(np.sum(events))
        _flatten(sub, name, out)
    return out


VARIANTS = {
    "baseline (15/12)": ({}, {}),
    "iterations 8": ({"opt.iterations": 8}, {}),
    "iterations 10": ({"opt.iterations": 10}, {}),
    "ls_iterations 6": ({"opt.ls_iterations": 6}, {}),
    "iterations 8, ls 6": ({"opt.iterations": 8, "opt.ls_iterations": 6}, {}),
    "ccd_iterations 12": ({"opt.ccd_iterations": 12}, {}),
    "no chamfer contacts": ({"no_chamfer": True}, {}),
    "tolerance 1e-6": ({"opt.tolerance": 1e-6}, {}),
    "ls 6, tolerance 1e-6": ({"opt.ls_iterations": 6, "opt.tolerance": 1e-6}, {}),
    "no graph_conditional": ({}, {"graph_conditional": False}),
    "njmax 128, 32 contacts/world": ({}, {}, {"njmax": 128, "contacts_per_world": 32}),
    "njmax 64": ({}, {}, {"njmax": 64}),
    "linesearch block 64": ({}, {"block_dim.linesearch_iterative": 64}),
    "linesearch block 16": ({}, {"block_dim.linesearch_iterative": 16}),
    "JTDAJ block 32": ({}, {"block_dim.update_gradient_JTDAJ_dense": 32}),
    "JTDAJ block 64": ({}, {"block_dim.update_gradient_JTDAJ_dense": 64}),
    "cholesky block 32": ({}, {"block_dim.update_gradient_cholesky": 32}),
    "pyramidal cone": ({"opt.cone": 0}, {}),
    "ccd block 32": ({}, {"block_dim.convex_ccd": 32}),
    "ccd block 128": ({}, {"block_dim.convex_ccd": 128}),
    "ccd block 256": ({}, {"block_dim.convex_ccd": 256}),
    "ccd_tolerance 1e-5": ({"opt.ccd_tolerance": 1e-5}, {}),
    "ccd_iterations 8": ({"opt.ccd_iterations": 8}, {}),
    "no multiccd": ({"opt.disableflags": 1 << 19}, {}),  # mjDSBL_MULTICCD
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--worlds", type=int, default=32768)
    ap.add_argument("--parts", default="trace,variants")
    ap.add_argument("--variants", default="")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    parts = args.parts.split(",")

    import warp as wp
    from mujoco.mjx.third_party import mujoco_warp as mjw

    from benchmarks.common import emit
    from mjxgrip import grasp

    task, sc, qpos0, stroke = _setup(args.worlds)
    na, nc, nl, _ = grasp.phase_steps(task)
    skipped = [p for p in ("trace", "kernels") if p in parts and not wp.get_device().is_cuda]
    if skipped:
        print(f"skipping {', '.join(skipped)}: GPU timing needs a CUDA device", file=sys.stderr)
    if "trace" in parts and wp.get_device().is_cuda:
        steps = set(range(na + 20, na + nc, 13))
        _, _, _, _, trace, _ = _run(mjw, wp, sc.model, task, qpos0, trace_steps=steps)
        flat = _flatten(trace)
        per_step = {k: v / len(steps) for k, v in sorted(flat.items(), key=lambda kv: -kv[1])}
        emit(
            {
                "part": "trace",
                "worlds": args.worlds,
                "steps_traced": len(steps),
                "ms_per_step": per_step,
            },
            args.out,
        )

    if "kernels" in parts and wp.get_device().is_cuda:
        steps = set(range(na + 20, na + nc + nl + 100, 17))
        _, _, _, _, kern, _ = _run(mjw, wp, sc.model, task, qpos0, kernel_steps=steps)
        total = sum(v[0] for v in kern.values())
        top = sorted(kern.items(), key=lambda kv: -kv[1][0])
        emit(
            {
                "part": "kernels",
                "worlds": args.worlds,
                "steps_timed": len(steps),
                "gpu_ms_per_step": total / len(steps),
                "kernels": [
                    {
                        "name": k,
                        "ms_per_step": v[0] / len(steps),
                        "launches_per_step": v[1] / len(steps),
                        "share": v[0] / total,
                    }
                    for k, v in top[:40]
                ],
            },
            args.out,
        )

    if "variants" in parts:
        names = [v for v in args.variants.split(";") if v] or list(VARIANTS)
        base = None
        for name in names:
            mopts, wopts, *sizes = VARIANTS[name]
            m = _variant_model(sc, mopts)
            secs, snaps, qvel, tm, _, peaks = _run(
                mjw, wp, m, task, qpos0, warp_opts=wopts, sizes=sizes[0] if sizes else None
            )
            aligned, status = _outcomes(sc, task, stroke, snaps, qvel, tm)
            rec = {
                "part": "variant",
                "variant": name,
                "worlds": args.worlds,
                "steps": int(round(float(tm[0]) / task.sim.timestep_s)),
                "run_s": secs,
                "rollouts_per_s": args.worlds / secs,
                "aligned": int(aligned.sum()),
                "success": int((status == grasp.Status.SUCCESS).sum()),
                "sim_failures": int((status == grasp.Status.SIM_FAILURE).sum()),
                "status_counts": np.bincount(status, minlength=5).tolist(),
                **peaks,
            }
            if base is None:
                base = (aligned, status)
            else:
                rec["aligned_agree"] = float((aligned == base[0]).mean())
                rec["status_agree"] = float((status == base[1]).mean())
            emit(rec, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
