"""JAX helpers shared by every layer (a leaf module: it imports nothing from mjxgrip).

- `host_jit(fn, ...)`: `fn` jitted and run on this process's CPU device with NumPy results, for
  host-side jnp code (the C engine, reports) that would otherwise run op by op.
- `host_keys(fn, *args)`: PRNG keys from hashable host arguments, computed in one CPU program.
- `to_host(tree)`: NumPy copies of every array, global arrays over several processes included.
- `map_prefix(fn, axes, arg)`: `fn(axis, leaf)` under an in_axes prefix tree.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

__all__ = ["host_device", "host_jit", "host_keys", "is_key", "map_prefix", "to_host"]


def map_prefix(fn: Callable[[Any, Any], Any], axes: Any, arg: Any) -> Any:
    """Apply `fn(axis, leaf)` to every leaf of `arg` under the in_axes prefix tree `axes`."""
    return jax.tree.map(
        lambda a, sub: jax.tree.map(lambda x: fn(a, x), sub),
        axes,
        arg,
        is_leaf=lambda x: x is None,
    )


def is_key(x) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def host_device() -> jax.Device:
    """This process's own CPU device (in a run over several processes, `jax.devices("cpu")[0]`
    is process 0's): where host-side JAX runs."""
    return jax.local_devices(backend="cpu")[0]


def host_jit(fn: Callable, **jit_kwargs) -> Callable:
    """`fn` jitted (`jax.jit(fn, **jit_kwargs)`) and run on the CPU device, with NumPy results:
    for host-side code (the C engine, reports) that would otherwise run jnp op by op, one
    compile per operation (slow, and on a GPU machine it would also move the data there).
    The arguments (but the `static_argnums` and `static_argnames`) are put on the CPU device
    explicitly, so that a caller under `jax.transfer_guard("disallow")` may pass host data. It
    runs on this process's own CPU device (`host_device`): in a run over several processes,
    every process may call it."""
    jitted = jax.jit(fn, **jit_kwargs)
    static = jit_kwargs.get("static_argnums", ())
    static = {static} if isinstance(static, int) else set(static)
    names = jit_kwargs.get("static_argnames", ())
    names = {names} if isinstance(names, str) else set(names)

    @functools.wraps(fn)
    def run(*args, **kwargs):
        cpu = host_device()
        args = tuple(a if i in static else jax.device_put(a, cpu) for i, a in enumerate(args))
        kwargs = {k: v if k in names else jax.device_put(v, cpu) for k, v in kwargs.items()}
        with jax.default_device(cpu):
            return jax.tree.map(np.asarray, jitted(*args, **kwargs))

    return run


@functools.cache
def _key_data_program(fn: Callable[..., Any]) -> Callable[[tuple], Any]:
    return host_jit(lambda args: jax.tree.map(jax.random.key_data, fn(*args)), static_argnums=0)


def host_keys(fn: Callable[..., Any], *args: Any) -> Any:
    """`fn(*args)`, PRNG keys (any pytree of key arrays) made from hashable host arguments
    (seeds, counts, tags), computed in one CPU program and put on the default device.

    The same bits as calling `fn(*args)` directly; but op by op its key operations are eager
    device programs, and on a GPU each is compiled on its own (tens of milliseconds each,
    on the critical path of a run's start). Compiled once per `fn` and `args`.
    """
    data = _key_data_program(fn)(tuple(args))
    return jax.tree.map(lambda d: jax.random.wrap_key_data(jax.device_put(d)), data)


def to_host(tree: Any) -> Any:
    """Host (NumPy) copies of every array, also of global arrays spanning several processes.

    A replicated array is read from a local shard; an array sharded over processes is
    all-gathered (a collective: then every process must call `to_host` on it).
    """

    def get(x):
        if is_key(x):
            return get(jax.random.key_data(x))
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if x.is_fully_replicated:
                return np.asarray(x.addressable_data(0))
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree.map(get, tree)
