"""mjxgrip.export: the design travels (config file, drawing, STL in mm)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mjxgrip import config, export, geometry
from mjxgrip.config import InputError


@pytest.fixture(scope="module")
def task():
    return config.load_task("smoke")


def _design(task, **mm):
    spec = dataclasses.replace(task.finger, **mm)
    return geometry.FingerParams.from_spec(spec)


def test_final_design_toml_loads_back_as_the_chosen_design(task, tmp_path):
    chosen = _design(task, cutdepth_mm=3.25, cutangle_deg=70.5, force_n=31.0, width_mm=14.0)
    batch = geometry.FingerParams(*(np.asarray(v)[None] for v in chosen))  # as run has it
    path = export.write_design_toml(
        tmp_path / export.DESIGN_FILE, export.design_task(task, batch, 7.25), note="a note"
    )
    loaded = config.load_task(path)
    assert loaded.finger == dataclasses.replace(
        task.finger, cutdepth_mm=3.25, cutangle_deg=70.5, force_n=31.0, width_mm=14.0
    )
    assert geometry.FingerParams.from_spec(loaded.finger).to_spec_dict() == chosen.to_spec_dict()
    assert loaded.vision == dataclasses.replace(task.vision, theta_step_deg=7.25)
    # the rest is the task that ran, not the built-in default's
    assert (loaded.perturb, loaded.align, loaded.sim) == (task.perturb, task.align, task.sim)
    assert "# a note" in path.read_text()


def test_design_task_refuses_a_batch_of_designs(task):
    two = geometry.FingerParams(*(np.stack([v, v]) for v in _design(task)))
    with pytest.raises(InputError, match="one finger design"):
        export.design_task(task, two, 5.0)


def test_stl_states_its_units_and_is_in_mm(task, tmp_path):
    import trimesh

    p = _design(task, length_mm=42.0, width_mm=11.0, depth_mm=18.0)
    path = export.write_stl(p, "v", tmp_path / export.STL_FILE)
    assert path.name.endswith("_mm.stl")
    head = path.read_bytes()[:80]
    assert head.startswith(b"mjxgrip finger (v cut), units: mm") and not head.startswith(b"solid")
    mesh = trimesh.load(path)
    np.testing.assert_allclose(sorted(mesh.extents), sorted([42.0, 11.0, 18.0]), atol=1e-3)
    in_m = trimesh.load(export.write_stl(p, "v", tmp_path / "m.stl", units="m"))
    np.testing.assert_allclose(in_m.extents * 1e3, mesh.extents, rtol=1e-6)
    with pytest.raises(InputError, match="units = 'in'"):
        export.write_stl(p, "v", tmp_path / "x.stl", units="in")


def test_cross_section_and_profile_are_the_design(task):
    p = _design(task, cutdepth_mm=4.0, cutangle_deg=90.0, width_mm=12.0, depth_mm=20.0)
    sec = export.cross_section_mm(p, "v")
    assert sec[:, 1].min() == pytest.approx(-12.0) and np.ptp(sec[:, 0]) == pytest.approx(20.0)
    inner = sec[(sec[:, 1] < 0) & (sec[:, 1] > -12.0)]
    assert inner[:, 1].min() == pytest.approx(-4.0, abs=1e-5)  # the V's apex, 4 mm deep
    face = sec[np.isclose(sec[:, 1], 0.0) & (np.abs(sec[:, 0]) < 9.9)]
    assert np.ptp(face[:, 0]) == pytest.approx(2 * 4.0 * math.tan(math.radians(45.0)), abs=1e-4)
    flat = export.cross_section_mm(p, "flat")
    assert set(np.round(flat[:, 1], 6)) == {0.0, -12.0}  # no groove
    prof = export.side_profile_mm(p)
    assert prof[:, 0].max() == pytest.approx(40.0)
    c = float(p.chfdepth) * 12.0  # the chamfer's height on the back face at the tip
    assert prof[2] == pytest.approx([40.0, -12.0 + c], abs=1e-4)


def test_finger_figure_labels_both_designs(task):
    init = _design(task)
    chosen = _design(task, cutdepth_mm=3.0, width_mm=15.0)
    fig = export.finger_figure(init, chosen, "v")
    assert len(fig.axes) == 2
    sec, prof = fig.axes
    assert sec.get_xlabel() == "y, lateral [mm]" and sec.get_ylabel().startswith("z, closing axis")
    assert (
        prof.get_xlabel() == "x, base to tip [mm]" and prof.get_ylabel() == "z, closing axis [mm]"
    )
    assert "cross-section" in sec.get_title() and "side profile" in prof.get_title()
    for ax in (sec, prof):
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert labels[0].startswith("initial: L 40.00 x W 12.00 x D 20.00 mm; groove 4.50 deep")
        assert labels[1].startswith("chosen: L 40.00 x W 15.00 x D 20.00 mm; groove 3.00 deep")
    # the chosen width is drawn as a dimension
    assert "15.00" in [t.get_text() for t in sec.texts]
    assert fig._suptitle.get_text() == "finger: initial and chosen design"


def test_write_design_files(task, tmp_path):
    init = _design(task)
    res = export.write_design_files(tmp_path, task, init, _design(task, cutdepth_mm=2.0), 6.0)
    for name in res.values():
        assert (tmp_path / name).stat().st_size > 0, name
    assert config.load_task(tmp_path / res["design"]).finger.cutdepth_mm == 2.0
