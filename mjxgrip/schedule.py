"""Overlap for `mjxgrip run` (`mjxgrip.pipeline` is its only caller): threads beside the device,
compiles ahead of their first call, and Python's garbage collection deferred over the start.

The libraries (api, optimize) run everything on the caller's thread; where host work can
overlap device work, their functions take a `submit(fn, *args) -> Future` hook and this module
provides it.

Every trace runs on the main thread, before the first execution: tracing a MuJoCo Warp rollout
loads and defines Warp kernels, and a trace in a thread beside a running Warp launch crashed the
process (a segfault in the launch, H100, 2026-12-17). Only XLA compiles (`compile_ahead`) and
host-only work (`figure_job`) run in threads.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import logging
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import jax

from mjxgrip._jax import host_device

log = logging.getLogger("mjxgrip")

__all__ = [
    "ahead_failed",
    "compile_ahead",
    "figure_job",
    "gc_deferred",
    "in_thread",
    "pool",
    "thread_submit",
    "timed",
    "trace_ahead",
]


def pool(num: int, name: str) -> ThreadPoolExecutor:
    """A pool of `num` threads named `name`-N."""
    return ThreadPoolExecutor(num, thread_name_prefix=name)


def in_thread(fn: Callable[..., Any], *args: Any, name: str) -> Future:
    """`fn(*args)` in a new daemon thread; its result or exception comes through the Future
    (a daemon thread, so that an error elsewhere is raised at once, not after `fn`)."""
    future: Future = Future()

    def run():
        if future.set_running_or_notify_cancel():
            try:
                future.set_result(fn(*args))
            except BaseException as e:  # noqa: BLE001 - handed to the caller through the future
                future.set_exception(e)

    threading.Thread(target=run, name=name, daemon=True).start()
    return future


def thread_submit(name: str) -> Callable[..., Future]:
    """A `submit(fn, *args) -> Future` hook (`api.prepare`'s) that runs each call in its own
    daemon thread named `name` (`in_thread`)."""
    return functools.partial(in_thread, name=name)


@contextlib.contextmanager
def timed(seconds: dict[str, float], name: str) -> Iterator[None]:
    """Time the block into seconds[name]."""
    t = time.perf_counter()
    try:
        yield
    finally:
        seconds[name] = time.perf_counter() - t


def figure_job(seconds: dict[str, float], name: str, fn: Callable[..., Any], *args) -> Any:
    """`fn(*args)` in a figure thread, timed into seconds[name], with JAX on the CPU device.

    The figure threads run beside the main thread's device programs, so they take host
    (NumPy) data only and run no program on the GPU: a program executed from a second thread
    while a MuJoCo Warp call captures its CUDA graph on the same stream breaks the capture (the
    default task's first run on an H100, 2026-12-21: Fig. 3's program beside the final
    evaluation, `CUDA_ERROR_STREAM_CAPTURE_UNSUPPORTED`, then a failed Warp allocation)."""
    with timed(seconds, name), jax.default_device(host_device()):
        return fn(*args)


def compile_ahead(executor: ThreadPoolExecutor, fn: Any, args: tuple) -> Future | None:
    """Trace `fn(*args)` here and compile it on `executor` (its compiled code is then what a
    call of `fn` with such arguments runs); a future, or None where `fn` is no jitted
    function."""
    lower = getattr(fn, "lower", None)
    if lower is None:
        return None
    return executor.submit(lower(*args).compile)


def ahead_failed(err: BaseException) -> None:
    """Log a failed trace or compile ahead: the later call compiles again (and raises)."""
    log.warning("compiling ahead failed (%s); compiling again where it is used", err)


def trace_ahead(fn: Callable[[], Any]) -> Any:
    """`fn()` (a trace, returning what to compile ahead), or None after logging its failure."""
    try:
        return fn()
    except Exception as e:
        ahead_failed(e)
        return None


@contextlib.contextmanager
def gc_deferred():
    """Python's automatic garbage collection off until `started()` (yielded) or the block's end.

    A run's start builds long-lived objects and little garbage: it imports MuJoCo Warp, builds
    the scene and its model and traces three programs, about 0.8 million Python objects that
    survive, with about 11k objects of cyclic garbage on the default task (with 40 vision
    scenes). The collector would traverse the growing heap again and again meanwhile: on the
    2-core CPU, with MuJoCo Warp's CPU backend, the task context and the three traces took
    27-31 s, 6-8 s of it in collections (eight of them full; timed with `gc.callbacks`), and
    `from mujoco import mjx` alone took 8-12 s with collection on, 4.5-6 s with it off.
    `started()` freezes the objects alive then (`gc.freeze`: later collections skip them) and
    turns collection back on (if it was on); the block's end unfreezes them. Where frozen
    objects existed before (the caller's own `gc.freeze`), nothing is frozen or unfrozen here.
    """
    enabled, own = gc.isenabled(), gc.get_freeze_count() == 0
    state = {"deferred": True, "froze": False}

    def started() -> None:
        if state["deferred"]:
            state["deferred"] = False
            if own:
                gc.freeze()
                state["froze"] = True
            if enabled:
                gc.enable()

    gc.disable()
    try:
        yield started
    finally:
        started()
        if state["froze"]:
            gc.unfreeze()
