"""Scale-out (mjxgrip.parallel): cluster detection, padding, sharded == single-device results on
4 forced CPU devices, and a two-process `jax.distributed` run on localhost.

The pytest process has already started JAX with one CPU device (and other test files must keep
seeing one), so everything multi-device runs in child processes of this file (`python
tests/test_parallel.py MODE ...`) with XLA_FLAGS=--xla_force_host_platform_device_count=N,
bounded by timeouts; the children report numbers as one JSON line and the asserts are here.

The sharded-vs-single equality uses pure-JAX design-batched functions (the finger geometry
`finger_boxes`, a toy with a per-row `while_loop` like MJX's solver, a CMA-ES objective): two
MJX compiles on CPU take 2-3 minutes, over the budget of this file. The MJX rollout check is the
slow test at the end (see its docstring for why it compares placements, not batch sizes).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

CHILD_TIMEOUT_S = 150


# ---------------------------------------------------------------------------------------------
# Child processes (also the __main__ of this file)


def _toy(params, shared):
    """Design-batched toy: a matmul, then a per-row while_loop with a data-dependent stop."""
    import jax
    import jax.numpy as jnp

    x = params @ shared

    def one(y):
        def cond(c):
            return (c[0] < 200) & (jnp.max(jnp.abs(c[1])) > 0.05)

        def body(c):
            return c[0] + 1, c[1] * 0.9 + 0.01 * jnp.sin(c[1])

        return jax.lax.while_loop(cond, body, (0, y))

    steps, y = jax.vmap(one)(x)
    return {"y": y, "steps": steps, "s": jnp.sum(jnp.exp(-(x**2)), -1)}


def _objective(key, unit):
    """A CMA-ES objective with common random numbers (one noise vector for the population)."""
    import jax
    import jax.numpy as jnp

    noise = jax.random.normal(key, (unit.shape[-1],))
    f = jnp.sum((unit - 0.3 + 0.01 * noise) ** 2, -1)
    return f, {"f2": 2.0 * f, "u0": unit[:, 0]}


def _same(a, b) -> bool:
    import jax

    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True)
    )


def _rel_diff(a, b) -> float:
    import jax

    out = 0.0
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        out = max(out, float(np.max(np.abs(x - y) / np.maximum(np.abs(y), 1e-6), initial=0.0)))
    return out


def child_four_devices() -> dict:
    """Sharded vs single-device results over meshes of 1-4 devices (6 rows: padding on 4)."""
    import jax
    import jax.numpy as jnp

    from mjxgrip import config, geometry, optimize, parallel

    out: dict = {"num_devices": len(jax.devices())}
    # Eighths in [-2, 2]: the toy's matmul is then exact in float32 whatever the summation order.
    # XLA picks its CPU dot kernel by shape, and with random normals a 3-row and a 6-row product
    # of the same rows differed by 1 ulp (AMD EPYC, AVX2), which says nothing about sharding.
    params = jax.random.randint(jax.random.key(0), (6, 5), -16, 17).astype(jnp.float32) / 8
    shared = jax.random.randint(jax.random.key(1), (5, 3), -16, 17).astype(jnp.float32) / 8
    ref = jax.jit(_toy)(params, shared)
    out["toy_steps"] = np.asarray(ref["steps"]).tolist()
    p0 = geometry.FingerParams.from_spec(config.FingerSpec())
    fingers = jax.tree.map(lambda x: x * (1.0 + 0.04 * jnp.arange(6.0)), p0)
    boxes = lambda p: geometry.finger_boxes(p, "v")  # noqa: E731
    ref_boxes = jax.jit(boxes)(fingers)

    spec = config.OptimizeSpec(population=6)
    key = jax.random.key(3)
    state0 = optimize.init_state(key, jnp.full((4,), 0.5, jnp.float32), spec=spec)
    plain = jax.jit(lambda k, s: optimize.generation_step(k, s, objective=_objective, spec=spec))
    plain_states, plain_recs, s = [], [], state0
    for _ in range(3):
        s, r = plain(key, s)
        plain_states.append(s)
        plain_recs.append(r)

    for devices in ("single", "2", "3", "auto"):
        mesh = parallel.device_mesh(devices)
        n = mesh.devices.size
        seen = []

        def spy(p, q, seen=seen):
            seen.append(p.shape[0])  # at trace time: the rows each device gets
            return _toy(p, q)

        got = jax.jit(parallel.shard_batch(spy, mesh, in_axes=(0, None)))(params, shared)
        eager = parallel.shard_batch(_toy, mesh, in_axes=(0, None))(params, shared)
        got_boxes = jax.jit(parallel.shard_batch(boxes, mesh))(fingers)
        step = parallel.sharded_generation_step(objective=_objective, spec=spec, mesh=mesh)
        s, diffs, ranks, pops = state0, [], [], []
        for g in range(3):
            s, r = step(key, s)
            rh = parallel.to_host(r)
            diffs.append(
                max(_rel_diff(parallel.to_host(s), plain_states[g]), _rel_diff(rh, plain_recs[g]))
            )
            ranks.append(
                np.array_equal(
                    np.argsort(rh.fitness), np.argsort(np.asarray(plain_recs[g].fitness))
                )
            )
            pops.append(np.array_equal(rh.unit_params, np.asarray(plain_recs[g].unit_params)))
        out[devices] = {
            "mesh": n,
            "local_rows": seen,
            "toy_equal": _same(got, ref),
            "toy_eager_equal": _same(eager, ref),
            "toy_shape": list(np.shape(got["y"])),
            "toy_devices": len(got["y"].sharding.device_set),
            "boxes_equal": _same(got_boxes, ref_boxes),
            "cma_rel_diff": diffs,
            "cma_ranking_equal": ranks,
            "cma_population0_equal": pops[0],
            "cma_generation": int(parallel.to_host(s.generation)),
        }
    try:
        parallel.device_mesh("5")
        out["too_many"] = ""
    except config.ConfigError as e:
        out["too_many"] = str(e)
    return out


def child_distributed(port: int, pid: int, folder: str) -> dict:
    """One of two processes (2 CPU devices each) of a localhost `jax.distributed` run."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    from jax.experimental import multihost_utils
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    from mjxgrip import config, optimize, parallel, pipeline

    folder = Path(folder)
    spec = config.ParallelSpec(
        coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=pid, timeout_s=60
    )
    info = parallel.initialize_distributed(spec)
    again = parallel.initialize_distributed(spec)
    out: dict = {
        "info": list(info),
        "idempotent": again is info,
        "process_index": jax.process_index(),
        "process_count": jax.process_count(),
        "local_devices": jax.local_device_count(),
        "global_devices": jax.device_count(),
        "primary": parallel.is_primary(),
    }
    mesh = parallel.device_mesh()
    out["mesh"] = int(mesh.devices.size)
    # psum over all 4 devices of both processes: device d holds the value d + 1
    row = NamedSharding(mesh, P(parallel.BATCH_AXIS))
    values = np.arange(1.0, 5.0, dtype=np.float32)
    x = jax.make_array_from_callback((4,), row, lambda idx: values[idx])
    total = jax.jit(
        jax.shard_map(
            lambda v: jax.lax.psum(v, parallel.BATCH_AXIS),
            mesh=mesh,
            in_specs=P("batch"),
            out_specs=P(),
        )
    )(x)
    out["psum"] = parallel.to_host(total).tolist()
    out["allgather"] = (
        np.asarray(multihost_utils.process_allgather(np.asarray([10 * pid + 1], np.int32)))
        .ravel()
        .tolist()
    )
    # a sharded population evaluation over both processes vs this process's own device
    unit = np.asarray(jax.random.uniform(jax.random.key(5), (6, 4)), np.float32)
    key = jax.random.key(6)
    sharded = jax.jit(parallel.ShardedObjective(_objective, mesh))(
        *parallel.replicate((key, unit), mesh)
    )
    local = jax.jit(_objective)(key, unit)
    out["population_devices"] = len(sharded[0].sharding.device_set)
    out["population_equal"] = _same(parallel.to_host(sharded), local)
    out["population_fitness"] = parallel.to_host(sharded[0]).tolist()
    # CMA-ES: 2 generations with checkpoints, then a resumed run to 3 == 3 uninterrupted
    ospec = config.OptimizeSpec(population=6, checkpoint_every=1)
    root = jax.random.key(7)
    state0 = optimize.init_state(root, jnp.full((4,), 0.5, jnp.float32), spec=ospec)
    ckpt = folder / "checkpoint.npz"
    run = lambda n, resume: parallel.run_sharded_generations(  # noqa: E731
        root,
        state0,
        objective=_objective,
        spec=ospec,
        mesh=mesh,
        num_generations=n,
        checkpoint=ckpt,
        resume=resume,
    )
    run(2, False)
    resumed, resumed_hist = run(3, True)
    straight, straight_hist = parallel.run_sharded_generations(
        root, state0, objective=_objective, spec=ospec, mesh=mesh, num_generations=3
    )
    out["resumed_generations"] = [int(r.generation) for r in resumed_hist]
    out["resume_equal"] = _same((resumed, resumed_hist), (straight, straight_hist))
    plain = jax.jit(lambda k, s: optimize.generation_step(k, s, objective=_objective, spec=ospec))
    s = state0
    for _ in range(3):
        s, _ = plain(root, s)
    out["cma_rel_diff_vs_local"] = _rel_diff(straight, s)
    out["best_fitness"] = float(straight.best_fitness)
    # the workflow's optimizer (pipeline.optimize_task) on the 2-process mesh: interrupted after
    # 2 generations and resumed to 3 == 3 straight == 3 on this process's own device
    wtask = config.TaskSpec(optimize=dataclasses.replace(ospec, num_generations=3))
    x0 = np.full((4,), 0.5, np.float32)

    def workflow(sub, gens, *, resume=False, mesh=mesh):
        t = dataclasses.replace(
            wtask, optimize=dataclasses.replace(wtask.optimize, num_generations=gens)
        )
        res = pipeline.optimize_task(
            t, folder / sub, evaluate=_objective, x0=x0, resume=resume, progress=False, mesh=mesh
        )
        return res

    workflow("wf", 2)
    parallel.barrier("wf interrupted")
    resumed_wf = workflow("wf", 3, resume=True)
    straight_wf = workflow("wf_straight", 3)
    local_wf = workflow(f"wf_local{pid}", 3, mesh=None)
    out["wf_resumed_from"] = resumed_wf.resumed_from
    out["wf_resume_equal"] = _same(
        (resumed_wf.best_unit, resumed_wf.history), (straight_wf.best_unit, straight_wf.history)
    )
    out["wf_rel_diff_vs_local"] = _rel_diff(straight_wf.history, local_wf.history)
    out["wf_best_unit"] = np.asarray(straight_wf.best_unit).tolist()
    out["wf_files"] = sorted(p.name for p in (folder / "wf_straight").iterdir())
    out["wrote"] = parallel.save_checkpoint_primary(folder / "again.npz", straight, [])
    out["again_exists"] = (folder / "again.npz").exists()  # after the barrier, on both
    # per-process benchmark records: gathered on every process, and files merged by process 0
    rec = {"name": "probe", "process_index": pid, "device": {"host": f"host{pid}", "n": 2}}
    out["gathered"] = [r["process_index"] for r in parallel.gather_records([rec])]
    (folder / f"proc{pid}.jsonl").write_text(json.dumps(rec) + "\n")
    parallel.barrier("records written")
    if parallel.is_primary():
        out["merged"] = parallel.merge_jsonl(
            [folder / "proc0.jsonl", folder / "proc1.jsonl"], folder / "merged.jsonl"
        )
    parallel.barrier("done")
    return out


def child_mjx_placement() -> dict:
    """MJX rollouts sharded over 2 devices: 3 designs (padded to 4), then the same designs in
    another order, so each design runs on the other device at another position."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from mjxgrip import config, geometry, grasp, parallel, scene

    sim = config.SimSpec(close_s=0.2, lift_s=0.08, hold_s=0.02, lift_mm=6.0)
    task = config.TaskSpec(sim=sim)
    sc = scene.build_scene(task)
    mx = mjx.put_model(sc.model)
    mesh = parallel.device_mesh("auto")
    cuts = [4.5, 4.0, 0.0]
    finger = lambda c: geometry.FingerParams.from_spec(  # noqa: E731
        dataclasses.replace(task.finger, cutdepth_mm=c)
    )
    stack = lambda cs: jax.tree.map(lambda *x: jnp.stack(x), *[finger(c) for c in cs])  # noqa: E731
    perts = jnp.array([[0, 0, 0], [0, 2e-3, 0]], jnp.float32)

    def local(m, p, q):
        bm, axes = scene.apply_designs_mjx(m, sc, p)
        return grasp.simulate_mjx(bm, axes, sc, task, q)

    fn = jax.jit(parallel.shard_batch(local, mesh, in_axes=(None, 0, None)))
    m, q = parallel.replicate((mx, perts), mesh)
    first = parallel.to_host(fn(m, parallel.replicate(stack(cuts), mesh), q))
    order = [2, 0, 1]
    second = parallel.to_host(fn(m, parallel.replicate(stack([cuts[i] for i in order]), mesh), q))
    back = jax.tree.map(lambda x: x[np.argsort(order)], second)
    held = grasp.classify(sc, task, grasp.Snapshots(*first), stack(cuts).stroke).status
    return {
        "mesh": int(mesh.devices.size),
        "shape": list(first.qpos_hold.shape),
        "equal": _same(first, back),
        "finite": bool(np.all(np.isfinite(first.qpos_hold))),
        "status": np.asarray(held).tolist(),
        "lateral_m": np.asarray(first.qpos_hold)[:, 1, sc.part_qpos_adr + 1].tolist(),
    }


# ---------------------------------------------------------------------------------------------
# Helpers of the parent (pytest) process


def _child_env(devices: int) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "OMPI_", "JAX_"))}
    env["JAX_PLATFORMS"] = "cpu"
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    return env


def _result(stdout: str, stderr: str) -> dict:
    lines = [ln for ln in stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, f"child printed no result; stderr tail:\n{stderr[-4000:]}"
    return json.loads(lines[-1][len("RESULT ") :])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def four_devices():
    proc = subprocess.run(
        [sys.executable, __file__, "four"],
        env=_child_env(4),
        capture_output=True,
        text=True,
        timeout=CHILD_TIMEOUT_S,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return _result(proc.stdout, proc.stderr)


@pytest.fixture(scope="module")
def distributed(tmp_path_factory):
    folder = tmp_path_factory.mktemp("dist")
    port = _free_port()
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, "dist", str(port), str(pid), str(folder)],
            env=_child_env(2),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for pid in (0, 1)
    ]
    deadline = time.monotonic() + CHILD_TIMEOUT_S
    outs = []
    try:
        for p in procs:
            outs.append(p.communicate(timeout=max(1.0, deadline - time.monotonic())))
    finally:
        for p in procs:  # only on a timeout or error: stop both children
            if p.poll() is None:
                p.kill()
                p.wait()
    for p, (_so, se) in zip(procs, outs, strict=True):
        assert p.returncode == 0, se[-4000:]
    return [_result(so, se) for so, se in outs], folder


# ---------------------------------------------------------------------------------------------
# In-process tests (one CPU device)


def test_parallel_spec_validation():
    from mjxgrip.config import ConfigError, ParallelSpec

    assert ParallelSpec(devices=2).devices == "2"  # a Python int is accepted, stored as text
    with pytest.raises(ConfigError, match=r"parallel\.devices = '0'"):
        ParallelSpec(devices="0")
    with pytest.raises(ConfigError, match=r"parallel\.devices = 'all'.*'auto', 'single'"):
        ParallelSpec(devices="all")
    with pytest.raises(ConfigError, match=r"parallel\.coordinator_address = 'node1'.*host:port"):
        ParallelSpec(coordinator_address="node1")
    with pytest.raises(ConfigError, match=r"parallel\.process_id = 2 is out of range.*\[-1, 1\]"):
        ParallelSpec(num_processes=2, process_id=2)


def test_detect_cluster_slurm_ompi_env_and_explicit():
    from mjxgrip.config import ConfigError, ParallelSpec
    from mjxgrip.parallel import detect_cluster

    assert detect_cluster(env={}).num_processes == 1
    slurm = {
        "SLURM_JOB_ID": "4100",
        "SLURM_PROCID": "5",
        "SLURM_LOCALID": "1",
        "SLURM_NODEID": "1",
        "SLURM_STEP_NODELIST": "gpu[007-008,011],cpu1",
        "SLURM_STEP_NUM_TASKS": "8",
        "SLURM_NTASKS": "16",
        "SLURM_STEP_TASKS_PER_NODE": "4(x2)",
    }
    info = detect_cluster(env=slurm)
    # first host of the list; port 61440 + 4100 % 4096; the step's task count wins
    assert info == ("slurm", "gpu007:61444", 8, 5, (1,))
    # one task per node sees all its GPUs; a task narrowed to one GPU keeps that one
    one = {**slurm, "SLURM_STEP_TASKS_PER_NODE": "1(x8)"}
    assert detect_cluster(env=one).local_device_ids is None
    assert detect_cluster(env={**slurm, "CUDA_VISIBLE_DEVICES": "3"}).local_device_ids is None
    with pytest.raises(ConfigError, match="local process 2 has no GPU"):
        detect_cluster(env={**slurm, "SLURM_LOCALID": "2", "CUDA_VISIBLE_DEVICES": "0,1"})
    # a batch script's shell (no srun step) is one process
    batch = {k: v for k, v in slurm.items() if k != "SLURM_STEP_NODELIST"}
    assert detect_cluster(env=batch).num_processes == 1
    ompi = {
        "OMPI_COMM_WORLD_SIZE": "4",
        "OMPI_COMM_WORLD_RANK": "3",
        "OMPI_COMM_WORLD_LOCAL_SIZE": "1",
        "OMPI_COMM_WORLD_LOCAL_RANK": "0",
        "OMPI_MCA_orte_hnp_uri": "1531576320.0;tcp://10.96.0.1,10.148.0.1:34911",
    }
    assert detect_cluster(env=ompi) == (
        "ompi",
        f"10.96.0.1:{1531576320 // 4096 % 4096 + 61440}",
        4,
        3,
        None,
    )
    with pytest.raises(ConfigError, match="coordinator_address is empty"):
        detect_cluster(env={k: v for k, v in ompi.items() if "hnp" not in k})
    # JAX's variables, and the spec over everything
    jaxenv = {"JAX_COORDINATOR_ADDRESS": "h:1234", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"}
    assert detect_cluster(env=jaxenv) == ("jax-env", "h:1234", 2, 1, None)
    spec = ParallelSpec(coordinator_address="10.0.0.1:999", num_processes=3, process_id=2)
    assert detect_cluster(spec, env={**slurm, **jaxenv}) == ("explicit", "10.0.0.1:999", 3, 2, None)
    with pytest.raises(ConfigError, match="process_id is -1"):
        detect_cluster(ParallelSpec(coordinator_address="a:1", num_processes=2), env={})
    with pytest.raises(ConfigError, match="JAX_NUM_PROCESSES='two' must be an integer"):
        detect_cluster(env={"JAX_NUM_PROCESSES": "two"})


def test_single_process_is_a_no_op_and_idempotent():
    import jax

    from mjxgrip import parallel
    from mjxgrip.config import ParallelSpec

    a = parallel.initialize_distributed(ParallelSpec(num_processes=1), env={})
    b = parallel.initialize_distributed(env={})
    assert a is b and a.num_processes == 1 and not jax.distributed.is_initialized()
    assert parallel.is_primary()
    with pytest.raises(RuntimeError, match="already called"):
        parallel.initialize_distributed(
            ParallelSpec(coordinator_address="h:1", num_processes=2, process_id=0), env={}
        )


def test_pad_batch_repeats_the_last_row_and_shard_batch_strips_it():
    import jax
    import jax.numpy as jnp

    from mjxgrip import parallel

    tree = {"a": jnp.arange(5.0), "b": jnp.arange(10.0).reshape(5, 2)}
    padded, size = parallel.pad_batch(tree, 4)
    assert size == 5
    np.testing.assert_array_equal(padded["a"], [0, 1, 2, 3, 4, 4, 4, 4])
    np.testing.assert_array_equal(padded["b"][5:], [[8, 9]] * 3)
    with pytest.raises(ValueError, match="one common leading size"):
        parallel.pad_batch({"a": jnp.zeros(3), "b": jnp.zeros(4)}, 2)
    mesh = parallel.device_mesh()
    assert mesh.axis_names == ("batch",) and mesh.devices.size == 1
    fn = jax.jit(parallel.shard_batch(lambda x, w: x * w, mesh, in_axes=(0, None)))
    np.testing.assert_array_equal(fn(jnp.arange(3.0), 2.0), [0.0, 2.0, 4.0])
    with pytest.raises(ValueError, match="one common leading size"):
        parallel.shard_batch(lambda x, y: x + y, mesh)(jnp.zeros(3), jnp.zeros(4))
    with pytest.raises(ValueError, match=r"output .* has shape \(\)"):
        parallel.shard_batch(lambda x: jnp.sum(x), mesh)(jnp.zeros(3))
    with pytest.raises(ValueError, match="only 0 or None"):
        parallel.shard_batch(lambda x: x, mesh, in_axes=1)(jnp.zeros((3, 2)))


def test_device_mesh_counts():
    from mjxgrip import parallel
    from mjxgrip.config import ConfigError

    assert parallel.device_mesh("single").devices.size == 1
    assert parallel.device_mesh(1).devices.size == 1
    with pytest.raises(
        ConfigError, match=r"parallel\.devices = '2' is out of range: allowed \[1, 1\]"
    ):
        parallel.device_mesh("2")


def test_merge_jsonl(tmp_path):
    from mjxgrip import parallel

    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    rec = lambda i, host: {"name": "grasp_scale", "i": i, "device": {"host": host}}  # noqa: E731
    a.write_text(json.dumps(rec(0, "n1")) + "\n\n" + json.dumps(rec(1, "n1")) + "\n")
    b.write_text(json.dumps(rec(2, "n2")) + "\n")
    out = tmp_path / "merged.jsonl"
    assert parallel.merge_jsonl([a, b], out) == 3
    merged = [json.loads(x) for x in out.read_text().splitlines()]
    assert [(r["i"], r["device"]["host"], r["source"]) for r in merged] == [
        (0, "n1", "a.jsonl"),
        (1, "n1", "a.jsonl"),
        (2, "n2", "b.jsonl"),
    ]
    b.write_text('{"name": "x", "device": {}}\n')
    with pytest.raises(ValueError, match=r"b\.jsonl:1: record 'x' has no host/device"):
        parallel.merge_jsonl([a, b], out)
    b.write_text("not json\n")
    with pytest.raises(ValueError, match=r"b\.jsonl:1: not a JSON line"):
        parallel.merge_jsonl([a, b], out)


# ---------------------------------------------------------------------------------------------
# 4 forced CPU devices


def test_four_devices_sharded_equals_single(four_devices):
    r = four_devices
    assert r["num_devices"] == 4
    assert len(set(r["toy_steps"])) > 1  # rows stop their while_loop at different iterations
    for devices, n, rows in (("single", 1, 6), ("2", 2, 3), ("3", 3, 2), ("auto", 4, 2)):
        m = r[devices]
        assert m["mesh"] == n
        assert m["local_rows"] == [rows]  # 6 designs on 4 devices: padded to 8, 2 per device
        assert m["toy_shape"] == [6, 3]  # padding stripped
        assert m["toy_equal"] and m["toy_eager_equal"] and m["boxes_equal"], devices
    assert r["2"]["toy_devices"] == 2  # the result is split over the mesh


def test_four_devices_sharded_cma_generation(four_devices):
    """The sharded CMA-ES step matches the single-device step: identical populations in the
    first generation and identical rankings; the objective's reductions may round 1 ulp apart
    (XLA fuses the unsharded objective into `ask`), which stays below 1e-5 over 3 generations."""
    for devices in ("single", "2", "3", "auto"):
        m = four_devices[devices]
        assert m["cma_population0_equal"], devices
        assert all(m["cma_ranking_equal"]), devices
        assert max(m["cma_rel_diff"]) < 1e-5, (devices, m["cma_rel_diff"])
        assert m["cma_generation"] == 3


def test_four_devices_count_too_large(four_devices):
    assert "parallel.devices = '5' is out of range: allowed [1, 4]" in four_devices["too_many"]


# ---------------------------------------------------------------------------------------------
# Two processes on localhost


def test_two_process_distributed_run(distributed):
    (r0, r1), folder = distributed
    for pid, r in enumerate((r0, r1)):
        assert r["info"][0] == "explicit" and r["info"][2:4] == [2, pid]
        assert r["idempotent"]
        assert (r["process_index"], r["process_count"]) == (pid, 2)
        assert (r["local_devices"], r["global_devices"], r["mesh"]) == (2, 4, 4)
        assert r["primary"] == (pid == 0)
        assert r["psum"] == [10.0]  # 1 + 2 + 3 + 4 over the devices of both processes
        assert r["allgather"] == [1, 11]
        assert r["population_devices"] == 4
        assert r["population_equal"]  # sharded over both hosts == this process's own device
        assert r["resumed_generations"] == [0, 1, 2]
        assert r["resume_equal"]  # resumed from process 0's checkpoint == uninterrupted
        assert r["cma_rel_diff_vs_local"] < 1e-5
        assert r["again_exists"]
        assert r["gathered"] == [0, 1]
    for r in (r0, r1):
        assert r["wf_resumed_from"] == 2 and r["wf_resume_equal"]
        assert r["wf_rel_diff_vs_local"] < 1e-5
    assert r0["wf_best_unit"] == r1["wf_best_unit"]
    assert {"checkpoint.npz", "optimization.json", "convergence.png"} <= set(r0["wf_files"])
    assert r0["population_fitness"] == r1["population_fitness"]
    assert r0["best_fitness"] == r1["best_fitness"]
    assert (r0["wrote"], r1["wrote"]) == (True, False)  # only process 0 writes checkpoints
    assert r0["merged"] == 2
    merged = [json.loads(x) for x in (folder / "merged.jsonl").read_text().splitlines()]
    assert [(m["process_index"], m["device"]["host"]) for m in merged] == [
        (0, "host0"),
        (1, "host1"),
    ]


# ---------------------------------------------------------------------------------------------
# MJX rollouts (slow: two MJX compiles on CPU)


@pytest.mark.slow
def test_mjx_rollouts_do_not_depend_on_device_or_position():
    """Real `simulate_mjx` sharded over 2 CPU devices: each design's rollout is bit-identical
    wherever it runs (another device, another row, beside another design or the padding).

    Not compared: against an unsharded run. MJX on CPU rounds differently for every compiled
    program (batch size, mesh, a jit constant vs argument model), and the contact dynamics of
    the short CI schedule grow that to millimetres of final part position; one device with 2
    and 4 designs differs as much (measured: 2.3 mm), so no tolerance would test the sharding.
    """
    proc = subprocess.run(
        [sys.executable, __file__, "mjx"],
        env=_child_env(2),
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    r = _result(proc.stdout, proc.stderr)
    assert r["mesh"] == 2 and r["shape"] == [3, 2, 10] and r["finite"]
    assert r["equal"]
    # and the rollouts are physics, not zeros: held grasps, grooves centre a 2 mm offset
    assert all(s in (0, 1) for row in r["status"] for s in row)
    assert abs(r["lateral_m"][0]) < 0.5e-3 and abs(r["lateral_m"][2]) > 1.5e-3


if __name__ == "__main__":
    mode = sys.argv[1]
    if mode == "four":
        result = child_four_devices()
    elif mode == "dist":
        result = child_distributed(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
    elif mode == "mjx":
        result = child_mjx_placement()
    else:
        raise SystemExit(f"unknown mode {mode!r}")
    print("RESULT " + json.dumps(result), flush=True)
