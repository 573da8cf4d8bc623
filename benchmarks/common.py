"""Shared benchmark plumbing: timing, and one JSON record per measurement (see STYLE.md)."""

from __future__ import annotations

import datetime
import json
import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable
from importlib import metadata
from typing import Any

_LIBS = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "warp-lang", "opencv-python-headless", "numpy")


def _commit() -> str:
    """HEAD's short hash, with "-dirty" when tracked files differ from it."""
    here = os.path.dirname(__file__)

    def git(*args: str) -> str:
        run = subprocess.run(["git", *args], capture_output=True, text=True, check=True, cwd=here)
        return run.stdout.strip()

    try:
        head = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except Exception:
        return "unknown"
    return head + ("-dirty" if dirty else "")


def _versions() -> dict[str, str]:
    out = {}
    for lib in _LIBS:
        try:
            out[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:
            pass
    return out


def device_info() -> dict[str, Any]:
    """The JAX default backend, device kind and count, plus the host's CPU count."""
    import jax

    devs = jax.devices()
    return {
        "backend": jax.default_backend(),
        "device_kind": devs[0].device_kind,
        "device_count": len(devs),
        "cpu_count": os.cpu_count(),
        "host": platform.node(),
    }


def time_fn(fn: Callable[[], Any], *, repeats: int = 5, warmup: int = 1) -> dict[str, float]:
    """Time `fn()` (which must block until its work is done): the first call is the compile."""
    t0 = time.perf_counter()
    fn()
    compile_s = time.perf_counter() - t0
    for _ in range(max(0, warmup - 1)):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {
        "compile_s": compile_s,
        "run_s_median": statistics.median(times),
        "run_s_min": min(times),
        "repeats": repeats,
    }


def record(name: str, **fields: Any) -> dict[str, Any]:
    """One JSON-serializable measurement with commit, UTC time, device and library versions."""
    rec = {
        "name": name,
        "commit": _commit(),
        "utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "device": device_info(),
        "versions": _versions(),
    }
    rec.update(fields)
    return json.loads(json.dumps(rec, default=jsonable))


def emit(rec: dict[str, Any], out: str = "") -> None:
    """Print one record as a JSON line and, given a path, append it there too."""
    line = json.dumps(rec)
    print(line, flush=True)
    if out:
        with open(out, "a") as f:
            f.write(line + "\n")


def apply_model_options(model: Any, variant: dict[str, Any]) -> None:
    """Set a variant's compiled-model options (`opt.NAME` keys) on an MjModel, in place;
    `opt.disableflags` bits are added to the model's. Other keys are left to the caller."""
    for key, val in variant.items():
        if key == "opt.disableflags":
            model.opt.disableflags |= val
        elif key.startswith("opt."):
            setattr(model.opt, key[4:], val)


def jsonable(x: Any) -> Any:
    try:
        import numpy as np

        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
    except ImportError:  # pragma: no cover
        pass
    return str(x)
