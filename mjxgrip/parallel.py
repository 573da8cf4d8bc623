"""Scale-out: design batches sharded over every device of a host, and over several hosts.

Devices. `device_mesh(spec)` builds a 1-D `jax.sharding.Mesh` with the axis `"batch"` over all
devices (of all processes), one local device, or a given count (`ParallelSpec.devices`).

Sharding. `shard_batch(fn, mesh, in_axes=...)` runs a *design-batched* function with its leading
(design) axis split over the mesh through `jax.shard_map`: every device runs `fn` on its own
slice of the designs, with no communication inside `fn`. A function is design-batched when row
i of every output depends only on row i of the batched inputs and on the replicated inputs
(`simulate_mjx`, `finger_boxes`, an objective `(key, unit (pop, n)) -> fitness (pop,)`,
`evaluate_batch`); a function that derives randomness from a row's position (`fold_in(key, i)`
with i = arange(batch)) must receive the global indices as a batched input instead, since
inside a shard `arange` counts the local rows. Why `shard_map` rather than letting the compiler
partition a jitted vmap: MJX's constraint solver is a `while_loop` whose stop test under vmap is
"any design not converged"; partitioned by GSPMD, that test becomes a cross-device all-reduce
per solver iteration, while under `shard_map` each device runs its own loop.

Same numbers. Rows never interact, so a row's result does not depend on the device, the
position or its neighbours (tested bit for bit, MJX rollouts included). Against the unsharded
function: bit-identical for the geometry and pure-JAX functions tested, but XLA compiles every
program (batch size, mesh, fusion with the caller's code) with its own rounding, so float32
results may differ in the last bit (a matmul's too: XLA picks its CPU dot kernel by shape); the
grasp contact dynamics amplify that (measured on CPU: mm of final part position between 2 and 4
designs on ONE device), so compare MJX runs only at one per-device batch and mesh.

Padding. A batch of D rows on n devices is padded to ceil(D / n) * n rows by repeating the LAST
row (a valid design, so the padded rows run the same finite physics instead of, say, a
zero-size finger), and the padding is stripped from every output, so callers always see D rows.
The padded rows cost up to n - 1 rows of wasted work: choose D as a multiple of n.

Designs x perturbations. Only the design axis is sharded; the perturbation set (P, 3) is
replicated. The reasons: all candidates of a generation share one perturbation set (common
random numbers), which is a few kB, so replicating it costs nothing; every per-design metric
(success rate, alignment sigma, compensation rate) is a reduction over perturbations that then
stays on one device; the mjx.Model is batched over designs, so a design-axis split moves each
device's model fields once; and the optimizer's population *is* the design axis, so the same
wrapper shards a CMA-ES generation. Per-design perturbations (D, P, 3) are sharded with their
designs. Evaluating fewer designs than devices leaves devices idle; for that case flatten the
grid first (repeat each design P times with per-design perturbations (D * P, 1, 3)).

Processes. `initialize_distributed(spec)` calls `jax.distributed.initialize` once, with the
coordinator address, process count and id taken from the spec, else from JAX_COORDINATOR_ADDRESS
/ JAX_NUM_PROCESSES / JAX_PROCESS_ID, else from SLURM (inside `srun`) or Open MPI (`mpirun`);
one process (nothing found) is a no-op. Every process then runs the same program (SPMD):
`device_mesh` spans all processes' devices, and a sharded computation is one global program.

Optimizer. `sharded_generation_step` is `optimize.generation_step` jitted with the objective's
population sharded over the mesh (`ShardedObjective`) and every other array replicated, so each
process holds the full state and records; `save_checkpoint_primary` writes from process 0 only
and `load_checkpoint_all` has every process read the same file (a shared file system).

Benchmarks. `gather_records` collects per-process JSON records on every process, and
`merge_jsonl(paths, out)` merges per-process JSONL files into one (`python -m mjxgrip.parallel
merge OUT IN...`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mjxgrip import grasp, optimize
from mjxgrip._jax import host_device, host_jit, host_keys, is_key, map_prefix, to_host
from mjxgrip.config import ConfigError, OptimizeSpec, ParallelSpec
from mjxgrip.files import atomic_write

__all__ = [
    "BATCH_AXIS",
    "ClusterInfo",
    "detect_cluster",
    "initialize_distributed",
    "is_primary",
    "barrier",
    "device_mesh",
    "pad_batch",
    "shard_batch",
    "sharded_simulate_mjx",
    "ShardedObjective",
    "replicate",
    "to_host",
    "host_device",
    "host_jit",
    "host_keys",
    "sharded_generation_step",
    "sharded_compiled",
    "map_prefix",
    "save_checkpoint_primary",
    "load_checkpoint_all",
    "run_sharded_generations",
    "gather_records",
    "merge_jsonl",
]

BATCH_AXIS = "batch"
"""The mesh axis the design (population) axis is sharded over."""


# ---------------------------------------------------------------------------------------------
# Processes


class ClusterInfo(NamedTuple):
    """How this process takes part in a multi-process run.

    Attributes:
      source: where `num_processes` came from: "explicit" (the spec), "jax-env", "slurm",
        "ompi", or "single" (one process).
      coordinator_address: "host:port" of process 0 (None for one process).
      num_processes: number of processes.
      process_id: this process's id in [0, num_processes).
      local_device_ids: the local GPUs this process uses (one process per GPU), or None for
        all visible ones.
    """

    source: str
    coordinator_address: str | None
    num_processes: int
    process_id: int
    local_device_ids: tuple[int, ...] | None


_SINGLE = ClusterInfo("single", None, 1, 0, None)
_INITIALIZED: ClusterInfo | None = None


def _first_slurm_host(nodelist: str) -> str:
    """First host of a SLURM hostlist: 'gpu[003-005,9],cpu1' -> 'gpu003'."""
    out, i = [], 0
    while i < len(nodelist):
        c = nodelist[i]
        if c == ",":
            break
        if c == "[":
            j = nodelist.find("]", i)
            if j < 0:
                raise ConfigError(f"SLURM node list {nodelist!r} has an unclosed '['")
            out.append(nodelist[i + 1 : j].split(",")[0].split("-")[0])
            i = j + 1
        else:
            out.append(c)
            i += 1
    return "".join(out)


def _slurm_tasks_on_node(env: Mapping[str, str]) -> int | None:
    """Tasks of this step on this node, from SLURM_STEP_TASKS_PER_NODE ('4(x2),2') and NODEID."""
    text = env.get("SLURM_STEP_TASKS_PER_NODE") or env.get("SLURM_TASKS_PER_NODE")
    if text:
        counts: list[int] = []
        for part in text.split(","):
            m = re.fullmatch(r"(\d+)(?:\(x(\d+)\))?", part.strip())
            if m is None:
                return None
            counts += [int(m.group(1))] * int(m.group(2) or 1)
        node = int(env.get("SLURM_NODEID", "0"))
        return counts[node] if node < len(counts) else None
    if env.get("SLURM_NTASKS_PER_NODE", "").isdigit():
        return int(env["SLURM_NTASKS_PER_NODE"])
    return None


def _local_device_ids(
    local_size: int | None, local_rank: int | None, env: Mapping[str, str]
) -> tuple[int, ...] | None:
    """One process per GPU when several processes share a node that shows them all its GPUs.

    A process alone on its node, or one whose launcher already narrowed CUDA_VISIBLE_DEVICES to
    one GPU (`srun --gpus-per-task=1`), uses all the GPUs it sees.
    """
    if not local_size or local_size <= 1 or local_rank is None:
        return None
    visible = env.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        count = len([v for v in visible.split(",") if v.strip()])
        if count == 1:
            return None
        if local_rank >= count:
            raise ConfigError(
                f"{local_size} processes share this node but CUDA_VISIBLE_DEVICES={visible!r} "
                f"lists {count} GPUs: local process {local_rank} has no GPU of its own"
            )
    return (local_rank,)


def _slurm(env: Mapping[str, str]) -> dict[str, Any] | None:
    # Inside an `srun` step only (like JAX's own detection): a batch script's shell also sees
    # SLURM_NTASKS, but it is one process, and initializing it as task 0 of N would hang.
    need = ("SLURM_JOB_ID", "SLURM_PROCID", "SLURM_STEP_NODELIST")
    count = env.get("SLURM_STEP_NUM_TASKS") or env.get("SLURM_NTASKS") or env.get("SLURM_NPROCS")
    if not all(k in env for k in need) or not count:
        return None
    port = env.get("JAX_COORDINATOR_PORT") or str(int(env["SLURM_JOB_ID"]) % 4096 + 61440)
    local_rank = int(env["SLURM_LOCALID"]) if "SLURM_LOCALID" in env else None
    return {
        "address": f"{_first_slurm_host(env['SLURM_STEP_NODELIST'])}:{port}",
        "num": int(count),
        "pid": int(env["SLURM_PROCID"]),
        "local": _local_device_ids(_slurm_tasks_on_node(env), local_rank, env),
    }


def _ompi(env: Mapping[str, str]) -> dict[str, Any] | None:
    if "OMPI_COMM_WORLD_SIZE" not in env or "OMPI_COMM_WORLD_RANK" not in env:
        return None
    address = None
    uri = env.get("OMPI_MCA_orte_hnp_uri")  # mpirun's own address (Open MPI <= 4)
    if uri:
        m = re.search(r"tcp://(.+?)[,:]|tcp6://\[(.+?)[,\]]", uri)
        if m is not None:
            job = int(uri.split(".", 1)[0]) // 4096
            port = env.get("JAX_COORDINATOR_PORT") or str(job % 4096 + 61440)
            address = f"{next(g for g in m.groups() if g)}:{port}"
    local_size = env.get("OMPI_COMM_WORLD_LOCAL_SIZE")
    local_rank = env.get("OMPI_COMM_WORLD_LOCAL_RANK")
    return {
        "address": address,
        "num": int(env["OMPI_COMM_WORLD_SIZE"]),
        "pid": int(env["OMPI_COMM_WORLD_RANK"]),
        "local": _local_device_ids(
            int(local_size) if local_size else None,
            int(local_rank) if local_rank else None,
            env,
        ),
    }


def _env_int(env: Mapping[str, str], name: str) -> int | None:
    value = env.get(name)
    if value is None or value == "":
        return None
    if not value.strip().lstrip("-").isdigit():
        raise ConfigError(f"environment variable {name}={value!r} must be an integer")
    return int(value)


def detect_cluster(
    spec: ParallelSpec | None = None, env: Mapping[str, str] | None = None
) -> ClusterInfo:
    """Resolve this process's place in a multi-process run (pure: reads `env`, starts nothing).

    Each of coordinator address, process count and process id comes from the first of: the
    spec (when not "", 0, -1), JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID,
    SLURM (SLURM_STEP_NUM_TASKS or SLURM_NTASKS or SLURM_NPROCS, SLURM_PROCID, first host of
    SLURM_STEP_NODELIST, port 61440 + job id mod 4096 or JAX_COORDINATOR_PORT), Open MPI
    (OMPI_COMM_WORLD_SIZE / _RANK, mpirun's address from OMPI_MCA_orte_hnp_uri).

    Args:
      spec: the ParallelSpec (default: all detected).
      env: the environment (default `os.environ`).

    Returns:
      ClusterInfo; `num_processes == 1` means a single-process run.

    Raises:
      ConfigError: several processes but no coordinator address or process id, or an id out of
        range.
    """
    spec = ParallelSpec() if spec is None else spec
    env = os.environ if env is None else env
    cluster, kind = None, None
    for name, probe in (("slurm", _slurm), ("ompi", _ompi)):
        if (found := probe(env)) is not None:
            cluster, kind = found, name
            break
    cluster = cluster or {}
    env_num = _env_int(env, "JAX_NUM_PROCESSES")
    if spec.num_processes:
        source, num = "explicit", spec.num_processes
    elif env_num is not None:
        source, num = "jax-env", env_num
    elif cluster:
        source, num = kind, cluster["num"]
    else:
        return _SINGLE
    if num < 1:
        raise ConfigError(f"the process count is {num} (from {source}): need at least 1")
    if num == 1:
        return _SINGLE
    address = (
        spec.coordinator_address or env.get("JAX_COORDINATOR_ADDRESS") or cluster.get("address")
    )
    if not address:
        raise ConfigError(
            f"{num} processes (from {source}) but parallel.coordinator_address is empty and no "
            "JAX_COORDINATOR_ADDRESS, SLURM step or mpirun address was found: set it to "
            "process 0's 'host:port'"
        )
    env_pid = _env_int(env, "JAX_PROCESS_ID")
    if spec.process_id >= 0:
        pid = spec.process_id
    elif env_pid is not None:
        pid = env_pid
    elif "pid" in cluster:
        pid = cluster["pid"]
    else:
        raise ConfigError(
            f"{num} processes (from {source}) but parallel.process_id is -1 (detect) and no "
            "JAX_PROCESS_ID, SLURM_PROCID or OMPI_COMM_WORLD_RANK is set: give this process's id"
        )
    if not 0 <= pid < num:
        raise ConfigError(f"parallel.process_id = {pid} is out of range: allowed [0, {num - 1}]")
    local = cluster.get("local") if source == kind else None
    return ClusterInfo(source, address, num, pid, local)


def initialize_distributed(
    spec: ParallelSpec | None = None, env: Mapping[str, str] | None = None
) -> ClusterInfo:
    """Join a multi-process run (`jax.distributed.initialize`); a no-op for one process.

    Call it first, before anything touches a JAX device. Idempotent: later calls return the
    first call's ClusterInfo (and raise if they resolve to a different run).

    Args:
      spec: the ParallelSpec (see `detect_cluster` for what is detected).
      env: the environment (default `os.environ`).

    Returns:
      ClusterInfo of this process.

    Raises:
      ConfigError: incomplete multi-process settings (see `detect_cluster`).
      RuntimeError: a second call for a different run, or JAX was used before the call.
    """
    global _INITIALIZED
    info = detect_cluster(spec, env)
    if _INITIALIZED is not None:
        same = info[1:4] == _INITIALIZED[1:4]
        if not same:
            raise RuntimeError(
                f"initialize_distributed was already called for {_INITIALIZED}; this call "
                f"resolves to {info}"
            )
        return _INITIALIZED
    if info.num_processes == 1:
        _INITIALIZED = info
        return info
    if jax.distributed.is_initialized():  # initialized by the caller's own code
        _INITIALIZED = info
        return info
    # JAX >= 0.6 defaults to gloo; older versions have no cross-process CPU collectives unless
    # asked (CPU-only runs and tests need them).
    if getattr(jax.config, "jax_cpu_collectives_implementation", "gloo") is None:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    timeout = (spec or ParallelSpec()).timeout_s
    try:
        jax.distributed.initialize(
            coordinator_address=info.coordinator_address,
            num_processes=info.num_processes,
            process_id=info.process_id,
            local_device_ids=list(info.local_device_ids) if info.local_device_ids else None,
            # everything is resolved above; JAX's own detection would otherwise pin one GPU
            # per process under SLURM even with one process per node
            cluster_detection_method="deactivate",
            initialization_timeout=timeout,
        )
    except RuntimeError as e:
        raise RuntimeError(
            f"jax.distributed.initialize failed for {info}: {e}. Call initialize_distributed "
            "before any other JAX call (jax.devices(), jnp arrays, jit)."
        ) from e
    _INITIALIZED = info
    return info


def is_primary() -> bool:
    """True on process 0 (the one that writes checkpoints, reports and merged results)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process reaches the barrier `name` (a no-op for one process)."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


# ---------------------------------------------------------------------------------------------
# Devices and sharding


def device_mesh(spec: ParallelSpec | str | int | None = None) -> Mesh:
    """A 1-D mesh with axis `BATCH_AXIS` ("batch") over the devices `spec.devices` picks.

    Args:
      spec: a ParallelSpec, or its `devices` value directly: "auto" (all devices of all
        processes), "single" (this process's first device), or a count N (the first N; over
        several processes N / num_processes from each). None = "auto".

    Returns:
      `jax.sharding.Mesh` of shape (num_devices,).

    Raises:
      ConfigError: a count larger than the devices there are, or not divisible by the number
        of processes.
    """
    if not isinstance(spec, ParallelSpec):
        spec = ParallelSpec(devices="auto" if spec is None else spec)
    all_devices = jax.devices()
    if spec.devices == "auto":
        devices = all_devices
    elif spec.devices == "single":
        devices = jax.local_devices()[:1]
    else:
        n = int(spec.devices)
        nproc = jax.process_count()
        if n > len(all_devices):
            raise ConfigError(
                f"parallel.devices = {spec.devices!r} is out of range: allowed [1, "
                f"{len(all_devices)}] ({len(all_devices)} {all_devices[0].platform} devices over "
                f"{nproc} process(es))"
            )
        if n % nproc:
            raise ConfigError(
                f"parallel.devices = {spec.devices!r}: over {nproc} processes the count must be a "
                f"multiple of {nproc} (the same number of devices from each)"
            )
        per = n // nproc
        by_proc: dict[int, list] = {}
        for d in all_devices:
            by_proc.setdefault(d.process_index, []).append(d)
        devices = [d for p in sorted(by_proc) for d in by_proc[p][:per]]
    return Mesh(np.array(devices), (BATCH_AXIS,))


def _num_shards(mesh: Mesh) -> int:
    if BATCH_AXIS not in mesh.shape:
        raise ValueError(f"mesh axes {tuple(mesh.shape)} have no {BATCH_AXIS!r} axis")
    return int(mesh.shape[BATCH_AXIS])


def pad_batch(tree: Any, multiple: int) -> tuple[Any, int]:
    """Pad the leading axis of every leaf to a multiple of `multiple` by repeating the last row.

    Args:
      tree: pytree of arrays sharing the leading size D >= 1.
      multiple: the device count.

    Returns:
      `(padded, D)`: leaves of leading size ceil(D / multiple) * multiple, and D.

    Raises:
      ValueError: leaves with different leading sizes, a scalar leaf, or D = 0.
    """
    leaves = jax.tree.leaves(tree)
    sizes = {int(jnp.shape(x)[0]) if jnp.ndim(x) else -1 for x in leaves}
    if not leaves or len(sizes) != 1 or min(sizes) < 1:
        raise ValueError(
            f"pad_batch needs leaves with one common leading size >= 1, got sizes "
            f"{sorted(sizes)} (-1 = a scalar)"
        )
    size = sizes.pop()
    extra = -size % multiple

    def pad(x):
        x = jnp.asarray(x)
        if not extra:
            return x
        return jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)], axis=0)

    return jax.tree.map(pad, tree), size


def shard_batch(
    fn: Callable[..., Any], mesh: Mesh, *, in_axes: int | None | tuple = 0
) -> Callable[..., Any]:
    """Run a design-batched function with its leading axis sharded over `mesh`'s "batch" axis.

    Pure and un-jitted (jit the result, or call it inside a jitted function). The batch is
    padded to a multiple of the device count by repeating its last row and the padding is
    stripped from the outputs (see the module docstring). Each device calls `fn` once on its
    slice: rows D / n of the batched inputs and all of the replicated ones.

    Inputs of an outer jit that calls the wrapped function must already live on the mesh's
    devices (`replicate(args, mesh)`, or build them inside the jit): jit refuses arrays
    committed to another device. Called eagerly, the wrapper copies them itself.

    Args:
      fn: `fn(*args) -> pytree`; every output leaf has the leading batch axis.
      mesh: a mesh with the axis "batch" (`device_mesh`).
      in_axes: like `jax.vmap`'s but 0 or None only: 0 = leading axis batched (sharded),
        None = replicated on every device; an int/None for all arguments, or a tuple with one
        pytree prefix per positional argument (e.g. an mjx.Model's in_axes).

    Returns:
      `wrapped(*args)` with `fn`'s outputs for all D rows, sharded over the mesh.

    Raises:
      ValueError (when called): batched inputs of different leading sizes, no batched input,
        or an output leaf without the leading batch axis.
    """
    num = _num_shards(mesh)
    row = PartitionSpec(BATCH_AXIS)
    rep = PartitionSpec()

    def wrapped(*args):
        axes = in_axes if isinstance(in_axes, tuple) else (in_axes,) * len(args)
        if len(axes) != len(args):
            raise ValueError(f"in_axes has {len(axes)} entries for {len(args)} arguments")
        for i, ax in enumerate(axes):
            bad = [a for a in jax.tree.leaves(ax) if a not in (0, None)]
            if bad:
                raise ValueError(f"in_axes of argument {i} has {bad}: only 0 or None allowed")
        sizes = {}
        for i, (arg, ax) in enumerate(zip(args, axes, strict=True)):
            lead = lambda a, x: (int(jnp.shape(x)[0]) if jnp.ndim(x) else -1) if a == 0 else None
            for path, n in jax.tree_util.tree_flatten_with_path(map_prefix(lead, ax, arg))[0]:
                sizes[f"argument {i}{jax.tree_util.keystr(path)}"] = n
        if not sizes or len(set(sizes.values())) != 1 or min(sizes.values()) < 1:
            raise ValueError(
                "shard_batch needs batched inputs (in_axes 0) with one common leading size "
                f">= 1, got {sizes or 'no batched input'} (-1 = a scalar)"
            )
        size = next(iter(sizes.values()))
        local = -(-size // num)
        # Called eagerly, inputs committed elsewhere (mjx.put_model commits to device 0) are
        # copied onto the mesh first; under an outer jit, they must already be there.
        args = tuple(_onto_mesh(a, mesh) for a in args)
        padded = [map_prefix(_pad_leaf(num), ax, a) for a, ax in zip(args, axes, strict=True)]
        specs = tuple(
            map_prefix(lambda a, _: row if a == 0 else rep, ax, arg)
            for arg, ax in zip(args, axes, strict=True)
        )

        def per_device(*local_args):
            out = fn(*local_args)
            for path, leaf in jax.tree_util.tree_flatten_with_path(out)[0]:
                shape = jnp.shape(leaf)
                if not shape or shape[0] != local:
                    raise ValueError(
                        f"output {jax.tree_util.keystr(path)} of the sharded function has shape "
                        f"{shape}: every output needs the leading batch axis ({local} rows per "
                        "device here)"
                    )
            return out

        out = jax.shard_map(per_device, mesh=mesh, in_specs=specs, out_specs=row, check_vma=False)(
            *padded
        )
        return jax.tree.map(lambda y: y[:size], out)

    return functools.wraps(fn)(wrapped)


def _onto_mesh(tree: Any, mesh: Mesh) -> Any:
    devices = set(mesh.devices.flat)

    def put(x):
        if isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer):
            if set(x.sharding.device_set) != devices:
                return replicate(x, mesh)
        return x

    return jax.tree.map(put, tree)


def _pad_leaf(num: int) -> Callable[[Any, Any], Any]:
    def pad(axis, x):
        if axis != 0:
            return x
        x = jnp.asarray(x)
        extra = -x.shape[0] % num
        return jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)]) if extra else x

    return pad


def sharded_simulate_mjx(
    mx: Any,
    in_axes: Any,
    scene: Any,
    task: Any,
    perturbations: jax.Array,
    *,
    mesh: Mesh,
    data: Any = None,
) -> Any:
    """`grasp.simulate_mjx` with the designs sharded over `mesh` (same arguments, same result).

    Args:
      mx, in_axes: the design-batched mjx.Model (`scene.apply_designs_mjx`) and its in_axes;
        its batched fields are split over the devices, the rest replicated.
      scene, task: as for `simulate_mjx` (static).
      perturbations: (P, 3) shared by all designs (replicated), or (D, P, 3) (sharded).
      mesh: the device mesh (`device_mesh`).
      data: optional template mjx.Data (`grasp.make_template_data`, needed for impl="warp"),
        replicated; size its buffers for ONE device's rollouts, ceil(D / n) * P.

    Returns:
      Snapshots with leading shape (D, P), sharded over the designs. Jit at the caller.
    """
    perts = jnp.asarray(perturbations, jnp.float32)
    pert_axis = 0 if perts.ndim == 3 else None

    def run(m, p, d):
        return grasp.simulate_mjx(m, in_axes, scene, task, p, data=d)

    return shard_batch(run, mesh, in_axes=(in_axes, pert_axis, None))(mx, perts, data)


# ---------------------------------------------------------------------------------------------
# Replicated state across processes


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Put every array of `tree` on every device of `mesh`, also across processes.

    Each process passes its own copy of the same values (host or local device arrays, typed
    PRNG keys included); leaves already replicated on `mesh` and abstract values (tracers,
    ShapeDtypeStruct) pass through unchanged.
    """
    sharding = NamedSharding(mesh, PartitionSpec())

    def put(x):
        if isinstance(x, jax.core.Tracer | jax.ShapeDtypeStruct):
            return x
        if isinstance(x, jax.Array) and x.sharding == sharding:
            return x
        if is_key(x):
            impl = jax.random.key_impl(x)
            return jax.random.wrap_key_data(put(jax.random.key_data(x)), impl=impl)
        if isinstance(x, jax.Array) and not x.addressable_shards:
            raise ValueError(
                f"replicate: an array of shape {x.shape} lives only on devices of other "
                f"processes ({sorted(d.id for d in x.sharding.device_set)}); note that "
                "mjx.put_model defaults to jax.devices()[0], which is process 0's: pass "
                "device=jax.local_devices()[0]"
            )
        host = np.asarray(x.addressable_data(0) if isinstance(x, jax.Array) else x)
        return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

    return jax.tree.map(put, tree)


# ---------------------------------------------------------------------------------------------
# Optimizer: population sharding, checkpoints


@dataclasses.dataclass(frozen=True)
class ShardedObjective:
    """An optimizer objective with the population sharded over `mesh` (hashable, so it can key
    `optimize`'s compile caches).

    `ShardedObjective(objective, mesh)(key, unit (pop, n))` calls
    `objective(key, unit_slice)` on every device with the same `key` (common random numbers)
    and its slice of the candidates; fitness (pop,) and aux leaves (pop, ...) come back
    replicated on every device, where CMA-ES's tell needs them.
    """

    objective: Callable[[jax.Array, jax.Array], Any]
    mesh: Mesh

    def __call__(self, key: jax.Array, unit_params: jax.Array) -> Any:
        rep = NamedSharding(self.mesh, PartitionSpec())
        # Pin the population replicated where it enters and the results where they leave, so
        # the partitioner does not spread the split back into ask and tell: a tell computed
        # from per-device partial sums rounds differently on every device count.
        # The barrier materializes the population once: without it XLA may recompute the bound
        # transform inside the padding's fusion, contracted differently (1 ulp), so the
        # objective would not see exactly the candidates the record reports.
        unit_params = jax.lax.optimization_barrier(
            jax.lax.with_sharding_constraint(unit_params, rep)
        )
        out = shard_batch(self.objective, self.mesh, in_axes=(None, 0))(key, unit_params)
        return jax.tree.map(lambda y: jax.lax.with_sharding_constraint(y, rep), out)


def sharded_generation_step(
    *, objective: Callable[[jax.Array, jax.Array], Any], spec: OptimizeSpec, mesh: Mesh
) -> Callable[[jax.Array, Any], tuple[Any, Any]]:
    """A jitted `optimize.generation_step` whose population is sharded over `mesh`.

    CMA-ES's ask and tell run replicated (they are tiny); only the objective is split, over all
    devices of all processes in `mesh`. Every process must call the step with the same key and
    state (SPMD); both are replicated onto the mesh first.

    Args:
      objective: a design-batched objective `(key, unit (pop, n)) -> fitness or (fitness, aux)`.
      spec: optimizer settings.
      mesh: the device mesh.

    Returns:
      `step(key, state) -> (new_state, record)`, both replicated on every device (`to_host`
      reads them on every process). `jax.eval_shape(step, key, state)` works.
    """
    rep = NamedSharding(mesh, PartitionSpec())
    jitted = _jitted_step(ShardedObjective(objective, mesh), spec, rep)

    def step(key, state):
        return jitted(replicate(key, mesh), replicate(state, mesh))

    return step


@functools.lru_cache(maxsize=16)
def _jitted_step(objective: ShardedObjective, spec: OptimizeSpec, rep: NamedSharding):
    return jax.jit(
        functools.partial(optimize.generation_step, objective=objective, spec=spec),
        out_shardings=rep,
    )


@functools.lru_cache(maxsize=16)
def sharded_compiled(
    objective: Callable[[jax.Array, jax.Array], Any], spec: OptimizeSpec, mesh: Mesh
):
    """`optimize.compiled` with the population sharded over `mesh`: `(step, evaluate_once)`,
    both taking host or replicated inputs and returning replicated outputs (SPMD over all
    processes of the mesh)."""
    sharded = ShardedObjective(objective, mesh)
    rep = NamedSharding(mesh, PartitionSpec())
    once = jax.jit(functools.partial(optimize.call_objective, sharded), out_shardings=rep)

    def evaluate_once(key, unit):
        return once(*replicate((key, unit), mesh))

    return sharded_generation_step(objective=objective, spec=spec, mesh=mesh), evaluate_once


def save_checkpoint_primary(
    path: str | Path, state: Any, history: Sequence[Any], *, meta: dict[str, Any] | None = None
) -> bool:
    """`optimize.save_checkpoint` on process 0 only; then every process waits for the file.

    Every process must call it (the arrays are read on each, and the barrier is collective).

    Returns:
      True on the process that wrote the file.
    """
    state_h = to_host(state)
    history_h = [to_host(r) for r in history]
    wrote = False
    if is_primary():
        optimize.save_checkpoint(path, state_h, history_h, meta=meta)
        wrote = True
    barrier(f"mjxgrip checkpoint {Path(path).name}")
    return wrote


def load_checkpoint_all(
    path: str | Path,
    *,
    state_template: Any,
    record_template: Any = None,
    mesh: Mesh | None = None,
) -> tuple[Any, list[Any], dict[str, Any]]:
    """Every process loads the same checkpoint (`optimize.load_checkpoint`) and checks that all
    of them read the same generation; with `mesh`, the state is replicated onto it.

    Raises:
      ValueError: as `optimize.load_checkpoint`; AssertionError: processes read different
        generations (no shared file system, or a file replaced mid-resume).
    """
    state, history, meta = optimize.load_checkpoint(
        path, state_template=state_template, record_template=record_template
    )
    if jax.process_count() > 1:
        multihost_utils.assert_equal(
            np.asarray([int(np.asarray(state.generation)), len(history)], np.int64),
            f"processes loaded different checkpoints from {path}",
        )
    if mesh is not None:
        state = replicate(state, mesh)
    return state, history, meta


def run_sharded_generations(
    key: jax.Array,
    state: Any,
    *,
    objective: Callable[[jax.Array, jax.Array], Any],
    spec: OptimizeSpec,
    mesh: Mesh,
    num_generations: int,
    checkpoint: str | Path | None = None,
    resume: bool = False,
    meta: dict[str, Any] | None = None,
) -> tuple[Any, list[Any]]:
    """Run CMA-ES generations with the population sharded, checkpointing from process 0.

    Resuming loads `checkpoint` on every process and continues from its generation; the keys
    of each generation depend only on `key` and the generation counter, so a resumed run equals
    an uninterrupted one. Checkpoints every `spec.checkpoint_every` generations and at the end.

    Args:
      key: the run's root key (the same on every process).
      state: initial `OptState` (`optimize.init_state`, the same on every process).
      objective, spec, mesh: as `sharded_generation_step`.
      num_generations: the generation to stop at (counting resumed ones).
      checkpoint: the checkpoint file on a file system every process reads, or None.
      resume: continue from `checkpoint` when it exists.
      meta: stored in the checkpoint.

    Returns:
      `(state, history)`: host copies (NumPy) of the final state and of every generation's
      record, the resumed ones included.
    """
    step = sharded_generation_step(objective=objective, spec=spec, mesh=mesh)
    history: list[Any] = []
    if resume and checkpoint is not None and Path(checkpoint).exists():
        state_shape, record_shape = jax.eval_shape(step, key, state)
        state, history, _ = load_checkpoint_all(
            checkpoint, state_template=state_shape, record_template=record_shape, mesh=mesh
        )
    start = int(to_host(state.generation))
    for gen in range(start, num_generations):
        state, record = step(key, state)
        history.append(to_host(record))
        last = gen + 1 == num_generations
        every = spec.checkpoint_every
        if checkpoint is not None and every and ((gen + 1) % every == 0 or last):
            save_checkpoint_primary(checkpoint, state, history, meta=meta)
    return to_host(state), history


# ---------------------------------------------------------------------------------------------
# Benchmark records


def gather_records(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every process's JSON records, concatenated in process order, on every process.

    A collective: every process must call it (with its own, possibly empty, list).
    """
    if jax.process_count() == 1:
        return list(records)
    data = np.frombuffer(json.dumps(list(records)).encode(), np.uint8)
    sizes = np.asarray(multihost_utils.process_allgather(np.asarray([data.size], np.int64)))
    buf = np.zeros(int(sizes.max()), np.uint8)
    buf[: data.size] = data
    everything = np.asarray(multihost_utils.process_allgather(buf))
    out: list[dict[str, Any]] = []
    for row, n in zip(everything, sizes.reshape(-1), strict=True):
        out += json.loads(bytes(row[: int(n)]).decode())
    return out


def _record_host(rec: dict[str, Any]) -> str | None:
    device = rec.get("device")
    if isinstance(device, dict) and device.get("host"):
        return str(device["host"])
    return str(rec["host"]) if rec.get("host") else None


def merge_jsonl(paths: Sequence[str | Path], out: str | Path) -> int:
    """Merge per-process JSON-lines benchmark files into one JSONL file (written atomically).

    Records keep their order (file by file); each must carry its host and device (the
    `device` dict of `benchmarks.common.record`, with `host`), and gets `source` = its file
    name. Blank lines are skipped.

    Args:
      paths: the per-process files.
      out: the merged file (replaced).

    Returns:
      The number of records written.

    Raises:
      ValueError: a line that is not a JSON object, or a record without host or device; the
        message names the file and line.
      FileNotFoundError: a missing input file.
    """
    merged = []
    for path in paths:
        path = Path(path)
        for lineno, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{lineno}: not a JSON line: {e}") from e
            if not isinstance(rec, dict):
                raise ValueError(f"{path}:{lineno}: a record must be a JSON object")
            if _record_host(rec) is None or not isinstance(rec.get("device"), dict):
                raise ValueError(
                    f"{path}:{lineno}: record {rec.get('name')!r} has no host/device: per-process "
                    "records need the 'device' dict (with 'host') of benchmarks.common.record"
                )
            rec.setdefault("source", path.name)
            merged.append(rec)
    atomic_write(Path(out), "".join(json.dumps(r) + "\n" for r in merged).encode())
    return len(merged)


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m mjxgrip.parallel merge OUT IN [IN ...]`: merge per-process JSONL files."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if len(argv) < 3 or argv[0] != "merge":
        print("usage: python -m mjxgrip.parallel merge OUT.jsonl IN.jsonl [IN.jsonl ...]")
        return 2
    n = merge_jsonl(argv[2:], argv[1])
    print(f"merged {n} records from {len(argv) - 2} files into {argv[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
