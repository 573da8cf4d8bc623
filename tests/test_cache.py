"""The on-disk vision cache: a later run loads exactly what the first computed, and only for the
same vision task on the same machine and code."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from mjxgrip import api, cache, config

STATE = api.vision_state_for  # uncached in memory: every call goes to the disk cache


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.setenv("MJXGRIP_CACHE_DIR", str(tmp_path / "c"))
    return tmp_path / "c"


@pytest.fixture(scope="module")
def vtask():
    vt = api.vision_key(config.load_task("smoke"))  # 6 scenes: the cache, not the table, counts
    return dataclasses.replace(vt, align=dataclasses.replace(vt.align, num_vision_scenes=6))


def _equal(a, b):
    ta, ma, _ = a
    tb, mb, _ = b
    for k in ("scores", "xy", "fine_angles", "truth"):
        np.testing.assert_array_equal(np.asarray(getattr(ta, k)), np.asarray(getattr(tb, k)))
        assert np.asarray(getattr(ta, k)).dtype == np.asarray(getattr(tb, k)).dtype
    for k in ("fine_step_rad", "range_rad", "gross_angle_rad", "gross_position_m"):
        assert getattr(ta, k) == getattr(tb, k)
    assert float(ma.intercept_s) == float(mb.intercept_s)
    assert float(ma.per_template_s) == float(mb.per_template_s) and ma.label == mb.label


def test_second_run_loads_what_the_first_computed(folder, vtask, monkeypatch):
    first = STATE(vtask)
    assert first[2]["source"] == "computed" and first[2]["path"]
    assert len(list(folder.glob("vision-*.npz"))) == 1
    second = STATE(vtask)
    assert second[2]["source"] == "cache" and second[2]["path"] == first[2]["path"]
    _equal(first, second)
    # and it equals a fresh computation with the cache off
    monkeypatch.setenv("MJXGRIP_CACHE_DIR", "off")
    _equal(second, STATE(vtask))


def test_other_vision_settings_miss(folder, vtask):
    other = dataclasses.replace(vtask, vision=dataclasses.replace(vtask.vision, seed=7))
    assert cache.vision_key(other)[0] != cache.vision_key(vtask)[0]
    STATE(vtask)
    assert cache.load_vision_state(other) is None
    fewer = dataclasses.replace(vtask, align=dataclasses.replace(vtask.align, num_vision_scenes=5))
    assert cache.load_vision_state(fewer) is None
    # the finger and the target rate are not part of the vision task: same entry
    assert api.vision_key(
        config.load_task("smoke", ["finger.cutdepth_mm=3.0", "align.target_rate=0.9"])
    ) == api.vision_key(config.load_task("smoke"))


def test_unusable_entries_are_computed_again(folder, vtask, caplog):
    good = STATE(vtask)
    path = folder / next(p.name for p in folder.glob("vision-*.npz"))
    path.write_bytes(b"not an npz")
    with caplog.at_level(logging.WARNING, logger="mjxgrip"):
        assert cache.load_vision_state(vtask) is None
    assert "unusable" in caplog.text
    again = STATE(vtask)  # recomputed and written over the broken entry
    assert again[2]["source"] == "computed"
    _equal(good, again)
    assert cache.load_vision_state(vtask) is not None
    # an entry whose stored key is another task's (a digest collision) is not used
    other = dataclasses.replace(vtask, vision=dataclasses.replace(vtask.vision, seed=7))
    key, _ = cache.vision_key(vtask)
    cache._entry(folder, cache.vision_key(other)[0]).write_bytes(path.read_bytes())
    assert cache.vision_key(other)[0] != key
    assert cache.load_vision_state(other) is None


def test_off_and_unwritable(tmp_path, monkeypatch, vtask, caplog):
    monkeypatch.setenv("MJXGRIP_CACHE_DIR", "off")
    assert cache.cache_dir() is None
    assert STATE(vtask)[2] == {"source": "computed", "path": None}
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("MJXGRIP_CACHE_DIR", str(blocker / "sub"))  # a folder under a file
    with caplog.at_level(logging.WARNING, logger="mjxgrip"):
        info = STATE(vtask)[2]
    assert info == {"source": "computed", "path": None}
    assert "could not write" in caplog.text
    monkeypatch.delenv("MJXGRIP_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.cache_dir() == tmp_path / "xdg" / "mjxgrip"


def test_only_the_newest_entries_are_kept(folder, vtask, monkeypatch):
    import os

    table, model, _ = STATE(vtask)
    monkeypatch.setattr(cache, "MAX_ENTRIES", 2)
    tasks = [
        dataclasses.replace(vtask, vision=dataclasses.replace(vtask.vision, seed=s))
        for s in (11, 12, 13)
    ]
    paths = []
    for i, t in enumerate(tasks):
        paths.append(cache.save_vision_state(t, table, model)["path"])
        os.utime(paths[-1], (1e9 + i, 1e9 + i))  # distinct ages, oldest first
    cache.save_vision_state(tasks[2], table, model)  # rewriting the newest prunes again
    left = sorted(p.name for p in folder.glob("vision-*.npz"))
    assert len(left) == 2 and os.path.basename(paths[0]) not in left
    assert cache.load_vision_state(tasks[2]) is not None


def test_compilation_cache_folder_and_its_size(tmp_path, monkeypatch):
    """`enable_compilation_cache`: off with the cache, else `<cache>/xla` trimmed to its size
    limit (oldest files first); a folder the user set is kept."""
    import os

    import jax

    before = jax.config.jax_compilation_cache_dir
    min_s = jax.config.jax_persistent_cache_min_compile_time_secs
    try:
        monkeypatch.setenv("MJXGRIP_CACHE_DIR", "off")
        assert cache.enable_compilation_cache() is None
        assert jax.config.jax_compilation_cache_dir == before
        monkeypatch.setenv("MJXGRIP_CACHE_DIR", str(tmp_path / "c"))
        xla = tmp_path / "c" / cache.XLA_SUBDIR
        xla.mkdir(parents=True)
        for i in range(3):
            (xla / f"entry{i}").write_bytes(b"x" * 100)
            os.utime(xla / f"entry{i}", (1e9 + i, 1e9 + i))  # entry0 is the oldest
        monkeypatch.setattr(cache, "XLA_MAX_BYTES", 250)
        assert cache.enable_compilation_cache() == xla
        assert jax.config.jax_compilation_cache_dir == str(xla)
        assert sorted(p.name for p in xla.iterdir()) == ["entry1", "entry2"]
        # the run's small compiles are kept too (JAX's default keeps those of 1 s or more)
        assert jax.config.jax_persistent_cache_min_compile_time_secs == cache.XLA_MIN_COMPILE_S
        jax.config.update("jax_compilation_cache_dir", str(tmp_path / "mine"))
        assert cache.enable_compilation_cache() == tmp_path / "mine"
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_s)
