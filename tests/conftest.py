"""Shared test setup: CPU JAX, markers, and compiled scenes shared per session."""

from __future__ import annotations

import os

# CPU unless asked to test on the GPU (MJXGRIP_TEST_GPU=1 on a GPU machine).
if os.environ.get("MJXGRIP_TEST_GPU") != "1":
    os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Tests compute every task's vision state (no on-disk cache from earlier runs); the cache's
# own tests point MJXGRIP_CACHE_DIR at a temporary folder.
os.environ["MJXGRIP_CACHE_DIR"] = "off"
# headless rendering (mjxgrip.render), as the `mjxgrip` command sets it: before MuJoCo's import
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402


def _has_gpu() -> bool:
    try:
        import jax

        return any(d.platform == "gpu" for d in jax.devices())
    except Exception:  # pragma: no cover
        return False


def pytest_collection_modifyitems(config, items):
    # the README's test command runs the same tests on a laptop as in CI: slow ones on request
    run_slow = os.environ.get("MJXGRIP_SLOW") == "1"
    gpu = None
    for item in items:
        if "slow" in item.keywords and not run_slow:
            item.add_marker(pytest.mark.skip(reason="slow test: set MJXGRIP_SLOW=1 to run it"))
        if "gpu" in item.keywords:
            if gpu is None:
                gpu = _has_gpu()
            if not gpu:
                item.add_marker(pytest.mark.skip(reason="needs a GPU"))
