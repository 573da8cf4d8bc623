"""On-disk cache of a task's vision state: the vision table and the runtime model.

Both depend only on the task's vision side (`api.vision_key`), not on the finger, and take
most of a task's preparation: on an H100 the 1000-scene table took 18.7 s and the OpenCV runtime
model 16.2 s of 38.9 s (benchmarks/RESULTS.md). A later run of a task with the same vision side
loads them instead.

The entry's key covers everything the values depend on: the vision task (its repr, and the
bytes of a mesh part's file), the source of the code that computes them (mjxgrip's vision
package, kernels, geometry, config, api and this module), the versions of mjxgrip, JAX and
OpenCV, the JAX device (a GPU's table differs from a CPU's in the last float bits) and the CPU
(the runtime model is timed on it). So a cached run gives what a fresh run on that machine
gives, except that the runtime model is the first run's measurement rather than a new one.

Location: `$MJXGRIP_CACHE_DIR`, else `$XDG_CACHE_HOME/mjxgrip`, else `~/.cache/mjxgrip`;
`MJXGRIP_CACHE_DIR=off` turns the cache off. The newest `MAX_ENTRIES` entries are kept. An
unreadable or mismatched entry is computed again and replaced (with a warning); a cache that
cannot be written is skipped with a warning.

`enable_compilation_cache` points JAX's persistent compilation cache at a folder beside them
(`xla/`), so that a repeated run does not compile its XLA programs again either.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import functools
import hashlib
import json
import logging
import os
import platform
from pathlib import Path
from typing import Any

import jax
import numpy as np

log = logging.getLogger("mjxgrip")

# bump when the stored layout changes
FORMAT = 1
# entries kept in the cache folder (the newest; every code change makes new ones)
MAX_ENTRIES = 16
_OFF = ("off", "0", "false", "no", "none")


def _table_fields() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """VisionTable's (array fields, static fields)."""
    from mjxgrip.vision import VisionTable

    fields = dataclasses.fields(VisionTable)
    static = tuple(f.name for f in fields if f.metadata.get("static"))
    return tuple(f.name for f in fields if f.name not in static), static


def cache_dir() -> Path | None:
    """The cache folder, or None when `MJXGRIP_CACHE_DIR` is "off"."""
    env = os.environ.get("MJXGRIP_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in _OFF or not env.strip() else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "mjxgrip"


@functools.lru_cache(maxsize=1)
def _code_digest() -> str:
    """sha256 of the source files the vision state is computed by."""
    import mjxgrip
    import mjxgrip.kernels

    root = Path(mjxgrip.__file__).parent
    files = sorted(
        [*(root / "vision").glob("*.py"), *Path(mjxgrip.kernels.__file__).parent.glob("*.py")]
    ) + [root / "geometry.py", root / "config.py", root / "api.py", Path(__file__)]
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _file_digest(path: str) -> str:
    try:
        return hashlib.sha256(Path(path).expanduser().read_bytes()).hexdigest()
    except OSError:
        return "unreadable"


def vision_key(vtask: Any) -> tuple[str, dict[str, Any]]:
    """(digest, what it is made of) of a vision task's cache entry on this machine."""
    import cv2  # optional dependency

    import mjxgrip

    dev = jax.devices()[0]
    meta = {
        "format": FORMAT,
        "task": repr(vtask),
        "part_file": _file_digest(vtask.part.path) if vtask.part.kind == "mesh" else "",
        "code": _code_digest(),
        "mjxgrip": mjxgrip.__version__,
        "jax": jax.__version__,
        "opencv": cv2.__version__,
        "device": f"{dev.platform}:{dev.device_kind}",
        "cpu": f"{_cpu_name()} x{os.cpu_count()}",
    }
    digest = hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()
    return digest, meta


def load_npz(path: str | Path, what: str, names: tuple[str, ...] | None = None) -> dict:
    """The arrays of an .npz file (all, or `names`), read eagerly with `allow_pickle=False`.

    Raises:
      InputError naming `what` (e.g. "checkpoint") and the file, and saying what is wrong:
      unreadable, not an .npz archive (a foreign file), truncated or corrupted, or an entry of
      `names` missing.
    """
    import zipfile
    import zlib

    from mjxgrip.config import InputError

    path = Path(path)
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as e:
        raise InputError(f"{what} {path} cannot be read: {e.strerror or e}") from None
    if magic.startswith(b"\x93NUM"):
        raise InputError(f"{what} {path} is a single NumPy array (.npy), not an .npz archive")
    if magic != b"PK\x03\x04":
        problem = "it is empty" if not magic else "it does not start with a zip header"
        raise InputError(
            f"{what} {path} is not an .npz archive ({problem}): a foreign or corrupted file"
        )
    try:
        # numpy leaves a file it opened itself open when the zip is bad: open it here
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
            missing = [n for n in names or () if n not in z.files]
            if missing:
                raise InputError(
                    f"{what} {path} has no {missing[0]!r} entry (it holds {sorted(z.files)}): "
                    "not a file mjxgrip wrote"
                )
            return {k: z[k] for k in (names or z.files)}
    except InputError:
        raise
    except (zipfile.BadZipFile, EOFError, zlib.error, OSError, ValueError, KeyError) as e:
        raise InputError(
            f"{what} {path} is truncated or corrupted ({type(e).__name__}: {e})"
        ) from None


def _entry(folder: Path, digest: str) -> Path:
    return folder / f"vision-{digest[:24]}.npz"


def _read(path: Path, expect: dict[str, Any]) -> tuple[Any, Any, dict[str, Any]]:
    """(VisionTable, RuntimeModel, stored header) of an entry whose key holds `expect`."""
    from mjxgrip import vision
    from mjxgrip.config import InputError

    names, static = _table_fields()
    z = load_npz(path, "vision state", ("meta", *names))
    try:
        stored = json.loads(str(z["meta"]))
        key = stored["key"]
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(f"vision state {path} has an unreadable header ({e})") from None
    if any(key.get(k) != v for k, v in expect.items()):
        diff = sorted(k for k, v in expect.items() if key.get(k) != v)
        raise InputError(f"vision state {path} was computed for another task (differs in {diff})")
    # transfers: `jnp.asarray` of a NumPy array compiles a program per shape (on a GPU)
    arrays = {k: jax.device_put(z[k]) for k in names}
    try:
        table = vision.VisionTable(**arrays, **{k: stored["table"][k] for k in static})
        model = vision.runtime_model_from_dict(stored["runtime_model"])
        str(stored["written"])
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"vision state {path} has a corrupted header ({e!r})") from None
    return table, model, stored


def _load(path: Path, expect: dict[str, Any], source: str) -> tuple[Any, Any, dict] | None:
    """`_read` with the report's info, or None (missing; unusable: warned, to be recomputed)."""
    if not path.exists():
        return None
    try:
        table, model, stored = _read(path, expect)
        info = {"source": source, "path": str(path), "written": str(stored["written"])}
    except Exception as e:  # noqa: BLE001 - any unreadable entry is recomputed
        log.warning("vision state %s is unusable (%s): computing it again", path, e)
        return None
    return table, model, info


def same_state(a: tuple[Any, Any, Any], b: tuple[Any, Any, Any]) -> bool:
    """Whether two (VisionTable, RuntimeModel, ...) hold the same values."""
    from mjxgrip import vision

    names, static = _table_fields()
    (ta, ma, *_), (tb, mb, *_) = a, b
    return (
        vision.runtime_model_to_dict(ma) == vision.runtime_model_to_dict(mb)
        and all(getattr(ta, k) == getattr(tb, k) for k in static)
        and all(
            np.array_equal(np.asarray(getattr(ta, k)), np.asarray(getattr(tb, k))) for k in names
        )
    )


def _write(path: Path, key: dict[str, Any], table: Any, model: Any) -> None:
    """Store an entry atomically (a concurrent reader sees the old entry or the new one)."""
    from mjxgrip import vision

    names, static = _table_fields()
    stored = {
        "key": key,
        "written": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "table": {k: float(getattr(table, k)) for k in static},
        "runtime_model": vision.runtime_model_to_dict(model),
    }
    arrays = {k: np.asarray(getattr(table, k)) for k in names}
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            np.savez(f, meta=np.asarray(json.dumps(stored)), **arrays)
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise


def load_vision_state(vtask: Any) -> tuple[Any, Any, dict[str, Any]] | None:
    """The cached (VisionTable, RuntimeModel, info) of a vision task, or None."""
    folder = cache_dir()
    if folder is None:
        return None
    digest, meta = vision_key(vtask)
    return _load(_entry(folder, digest), meta, "cache")


def save_vision_state(vtask: Any, table: Any, model: Any) -> dict[str, Any]:
    """Store a vision task's state; returns the info for the report (where it went)."""
    info: dict[str, Any] = {"source": "computed", "path": None}
    folder = cache_dir()
    if folder is None:
        return info
    digest, meta = vision_key(vtask)
    path = _entry(folder, digest)
    try:
        _write(path, meta, table, model)
    except OSError as e:
        log.warning("could not write the vision cache %s (%s): continuing without it", path, e)
        return info
    _prune(folder)
    info["path"] = str(path)
    return info


def _prune(folder: Path) -> None:
    """Delete all but the `MAX_ENTRIES` newest entries."""

    def mtime(p: Path) -> float:
        try:
            return p.stat().st_mtime
        except OSError:  # removed meanwhile by another process
            return 0.0

    entries = sorted(folder.glob("vision-*.npz"), key=mtime, reverse=True)
    for old in entries[MAX_ENTRIES:]:
        with contextlib.suppress(OSError):
            old.unlink()


# JAX's persistent compilation cache: a later run of a task loads its compiled executables
# (the generation step, the evaluations) instead of compiling them again. Kept under this size
# (the least recently written files go first).
XLA_SUBDIR = "xla"
XLA_MAX_BYTES = 4 << 30
# compiles shorter than this are not worth a cache file (JAX's own default is 1 s)
XLA_MIN_COMPILE_S = 0.1


def enable_compilation_cache() -> Path | None:
    """Use JAX's persistent compilation cache in `cache_dir()/xla` for this process.

    For entry points that own the process (`mjxgrip run`, the benchmarks); call it before the
    first compile (JAX decides once per process whether the cache is on). A folder the user
    configured (`jax_compilation_cache_dir`, `JAX_COMPILATION_CACHE_DIR`) is kept. Returns the
    folder in use, or None (`MJXGRIP_CACHE_DIR=off`, or it cannot be created: warned).
    """
    own = jax.config.jax_compilation_cache_dir
    if own:
        return Path(own)
    folder = cache_dir()
    if folder is None:
        return None
    path = folder / XLA_SUBDIR
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        log.warning("could not create the compilation cache %s (%s): compiling afresh", path, e)
        return None
    _prune_bytes(path, XLA_MAX_BYTES)
    jax.config.update("jax_compilation_cache_dir", str(path))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        # JAX keeps only compiles of 1 s or more; a run's many small ones (the figures', the
        # host-side jits') add up to seconds, so keep every compile of 0.1 s or more
        jax.config.update("jax_persistent_cache_min_compile_time_secs", XLA_MIN_COMPILE_S)
    return path


def _prune_bytes(folder: Path, limit: int) -> None:
    """Delete the oldest files of `folder` until the rest take at most `limit` bytes."""
    files = []
    for f in folder.iterdir():
        with contextlib.suppress(OSError):
            st = f.stat()
            if f.is_file():
                files.append((st.st_mtime, st.st_size, f))
    total = sum(size for _, size, _ in files)
    for _, size, f in sorted(files, key=lambda x: x[0]):
        if total <= limit:
            break
        with contextlib.suppress(OSError):
            f.unlink()
            total -= size


# A run folder's own copy (`mjxgrip run` writes it next to its checkpoint): `--resume` uses it
# whatever the machine, so a resumed run continues with the interrupted run's runtime model (a
# measurement) and table, even where the cache is off or the run moved to another host.
RUN_FILE = "vision_state.npz"


def _run_key(vtask: Any) -> dict[str, Any]:
    return {"format": FORMAT, "task": repr(vtask)}


def save_run_state(path: str | Path, vtask: Any, table: Any, model: Any) -> None:
    """Write a run folder's copy of its vision state (raises OSError if it cannot)."""
    _write(Path(path), {**vision_key(vtask)[1], **_run_key(vtask)}, table, model)


def load_run_state(
    path: str | Path, vtask: Any, *, strict: bool = False
) -> tuple[Any, Any, dict[str, Any]] | None:
    """A run folder's copy for this vision task, or None (missing, or unusable: warned).

    Args:
      strict: an unusable copy (corrupted, truncated, foreign, another task's) raises
        InputError instead: `--resume`, which must not replace the run's own measurement.
    """
    path = Path(path)
    if not strict:
        return _load(path, _run_key(vtask), "run folder")
    if not path.exists():
        return None
    from mjxgrip.config import InputError

    try:
        table, model, stored = _read(path, _run_key(vtask))
    except InputError as e:
        raise InputError(
            f"{e}; remove it to resume with a newly computed vision state (the result may then "
            "differ from the uninterrupted run's)"
        ) from None
    return (
        table,
        model,
        {"source": "run folder", "path": str(path), "written": str(stored["written"])},
    )
