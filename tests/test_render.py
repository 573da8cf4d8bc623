"""mjxgrip.render: the replay is the simulated rollout, the pictures show the state."""

from __future__ import annotations

import math

import jax
import mujoco
import numpy as np
import pytest

from mjxgrip import align, api, config, geometry, grasp, render
from mjxgrip import scene as scene_lib
from mjxgrip.config import InputError

W, H = 64, 48


@pytest.fixture(scope="module")
def setup():
    task = config.load_task("smoke")
    part = api.task_part(task.part)
    sc = scene_lib.build_scene(task, part)
    params = geometry.FingerParams.from_spec(task.finger)
    return task, sc, params, render.render_model(sc, params)


def _mask(img: np.ndarray, rgba) -> np.ndarray:
    """Pixels of a colour: shading scales the colour, so compare channel ratios."""
    img = img.astype(np.float64) + 1.0
    c = np.asarray(rgba[:3]) + 1 / 255
    ratio = img / img.max(-1, keepdims=True)
    want = c / c.max()
    return (np.abs(ratio - want).max(-1) < 0.12) & (img.max(-1) > 30)


def _centroid(mask: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(mask)
    return np.array([cols.mean() + 0.5, rows.mean() + 0.5])  # pixel centres, as `project`


def _part_centre(model, sc, qpos) -> np.ndarray:
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_forward(model, d)
    verts = np.concatenate([np.asarray(h.vertices) for h in sc.part.hulls])
    lo, hi = verts.min(0), verts.max(0)
    b = sc.part_body_id
    return d.xpos[b] + d.xmat[b].reshape(3, 3) @ ((lo + hi) / 2)


def test_replay_is_the_simulated_rollout(setup):
    task, sc, params, model = setup
    perts = np.array([[0.0, 0.0, 0.0], [0.0015, -0.001, math.radians(5.0)]])
    batch = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], params)
    snaps = grasp.simulate_c(sc, task, batch, perts, num_threads=1)
    ends = render.phase_end_steps(task)
    for k, p in enumerate(perts):
        q = render.replay(model, sc, task, params, p, [ends["close"], ends["lift"], ends["hold"]])
        np.testing.assert_array_equal(q[0], snaps.qpos_close[0, k])
        np.testing.assert_array_equal(q[1], snaps.qpos_lift[0, k])
        np.testing.assert_array_equal(q[2], snaps.qpos_hold[0, k])
    # only colours differ from the simulated model
    sim = scene_lib.apply_design_c(sc, params)
    np.testing.assert_array_equal(model.geom_size, sim.geom_size)
    np.testing.assert_array_equal(model.geom_pos, sim.geom_pos)
    assert not np.array_equal(model.geom_rgba, sim.geom_rgba)


def test_camera_frame_is_mujocos(setup):
    task, sc, params, model = setup
    q = render.replay(model, sc, task, params, np.zeros(3), [render.phase_end_steps(task)["close"]])
    d = mujoco.MjData(model)
    d.qpos[:] = q[0]
    mujoco.mj_forward(model, d)
    with mujoco.Renderer(model, H, W) as r:
        for view in render.VIEWS:
            cam = render.camera(sc, params, q[0], view)
            r.update_scene(d, cam)
            pos, fwd, up = render.camera_frame(cam)
            eyes = [np.array(r.scene.camera[i].pos) for i in range(2)]  # the stereo pair
            np.testing.assert_allclose((eyes[0] + eyes[1]) / 2, pos, atol=1e-6)
            np.testing.assert_allclose(np.array(r.scene.camera[0].forward), fwd, atol=1e-6)
            np.testing.assert_allclose(np.array(r.scene.camera[0].up), up, atol=1e-6)


def test_render_is_not_blank_and_the_part_is_where_the_state_says(setup):
    task, sc, params, model = setup
    close = render.phase_end_steps(task)["close"]
    q = render.replay(model, sc, task, params, np.zeros(3), [close])[0]
    # the same state with the part 3 mm along +x, 8 mm towards the front camera (-y: in front
    # of the fingers) and 6 mm up: the picture must follow the state
    moved = q.copy()
    moved[sc.part_qpos_adr : sc.part_qpos_adr + 3] += (0.003, -0.008, 0.006)
    imgs = render.render_states(model, sc, params, np.stack([q, moved]), width=W, height=H)
    assert imgs.shape == (2, len(render.VIEWS), H, W, 3) and imgs.dtype == np.uint8
    fovy = model.vis.global_.fovy
    for j, view in enumerate(render.VIEWS):
        img = imgs[0, j]
        assert img.astype(float).std() > 10.0, view.name  # not blank
        spots = []
        for i, state in enumerate((q, moved)):
            mask = _mask(imgs[i, j], render.PART_RGBA)
            assert mask.sum() > 20, (view.name, i)
            cam = render.camera(sc, params, state, view)
            want = render.project(_part_centre(model, sc, state)[None], cam, W, H, fovy)[0]
            got = _centroid(mask)
            assert np.linalg.norm(got - want) < 2.5, (view.name, i, got, want)
            spots.append(got)
        # the displacement shows (> 2 px at this size), so a picture of the wrong state fails
        assert np.linalg.norm(spots[1] - spots[0]) > 2.0, (view.name, spots)


def test_the_fingers_are_where_the_state_says(setup):
    task, sc, params, model = setup
    close = render.phase_end_steps(task)["close"]
    q = render.replay(model, sc, task, params, np.zeros(3), [close])[0]
    img = render.render_states(model, sc, params, q[None], render.VIEWS[:1], width=W, height=H)
    front = render.VIEWS[0]
    mask = _mask(img[0, 0], render.FINGER_RGBA)
    d = mujoco.MjData(model)
    d.qpos[:] = q
    mujoco.mj_forward(model, d)
    cam = render.camera(sc, params, q, front)
    cols = []
    for side in (0, 1):  # left finger (-x) left in the front view, right finger right
        centre = d.geom_xpos[list(sc.finger_geom_ids[side])].mean(0)
        col, row = render.project(centre[None], cam, W, H, model.vis.global_.fovy)[0]
        near = mask[
            max(0, int(row) - 2) : int(row) + 3, max(0, int(col) - 2) : int(col) + 3
        ]  # the finger's colour at (and around) its projected centre
        assert near.any(), (side, col, row)
        cols.append(col)
    assert cols[0] < W / 2 < cols[1]
    half = int(round((cols[0] + cols[1]) / 2))
    left = _centroid(mask[:, :half])[0]
    right = _centroid(mask[:, half:])[0] + half
    assert abs(left - cols[0]) < 3.0 and abs(right - cols[1]) < 3.0, (left, right, cols)


def test_grasp_pictures_and_gif(setup, tmp_path):
    from PIL import Image

    task, sc, params, _ = setup
    res = render.grasp_pictures(
        sc,
        task,
        params,
        [0.001, 0.0, 0.0],
        tmp_path,
        "g",
        width=W,
        height=H,
        gif=True,
        gif_frames=5,
        gif_size=(W, H),
    )
    with Image.open(tmp_path / res["png"]) as png:
        assert png.size[0] > 2 * W  # a sheet of panels
    with Image.open(tmp_path / res["gif"]) as gif:
        assert gif.n_frames == 5 and gif.size == (W, H)
        frames = []
        for k in range(gif.n_frames):
            gif.seek(k)
            frames.append(np.asarray(gif.convert("RGB"), np.float64))
    # the clip moves: the hand closes and lifts
    assert np.abs(frames[-1] - frames[0]).mean() > 1.0


def test_grasp_sheet_titles_every_panel(setup):
    imgs = np.zeros((2, 2, H, W, 3), np.uint8)
    fig = render.grasp_sheet(imgs, ("close", "hold"), render.VIEWS, "a title")
    titles = [ax.get_title() for ax in fig.axes]
    assert len(titles) == 4
    assert titles[0].startswith("end of the close: ") and titles[3].startswith("end of the hold")
    assert fig._suptitle.get_text() == "a title"


def test_pick_grasps(setup):
    task = setup[0]
    S = grasp.Status
    perts = np.array(
        [
            [0, 0, 0],
            [0.001, 0, 0],
            [0.002, 0, 0],
            [-0.002, 0, 0.1],
            [0.0, 0.001, 0.0],
            [0.002, 0.002, 0.1],
        ]
    )
    status = np.array([S.SUCCESS, S.SUCCESS, S.DROPPED, S.SUCCESS, S.DROPPED, S.DROPPED])
    aligned = np.array([True, True, False, False, False, False])
    error = np.zeros((6, 3))
    error[1, 0] = 0.4e-3  # 0.8 of tol_x
    tilt = np.zeros(6)
    picked = render.pick_grasps(task, perts, status, aligned, error, tilt, nominal=0)
    assert picked["nominal"]["index"] == 0 and picked["nominal"]["outcome"] == "aligned"
    assert picked["worst_aligned"]["index"] == 1
    assert picked["worst_aligned"]["error_over_tolerance"] == pytest.approx(0.8)
    # dropped (3 of 4) beats misaligned (1); the mildest dropped grasp is index 4
    f = picked["failure"]
    assert (f["outcome"], f["count"], f["of"], f["index"]) == ("dropped", 3, 4, 4)
    none_failed = render.pick_grasps(
        task, perts[:2], status[:2], aligned[:2], error[:2], tilt[:2], 0
    )
    assert set(none_failed) == {"nominal", "worst_aligned"}


def test_bad_input_is_a_clear_error(setup):
    task, sc, params, model = setup
    with pytest.raises(InputError, match="3 finite numbers"):
        render.replay(model, sc, task, params, [0.0, np.nan, 0.0], [1])
    with pytest.raises(InputError, match="outside the schedule"):
        render.replay(model, sc, task, params, np.zeros(3), [10**7])
    with pytest.raises(InputError, match="offscreen buffer"):
        render.render_states(model, sc, params, model.qpos0[None], width=4000, height=48)
    with pytest.raises(InputError, match="must agree"):
        render.pick_grasps(task, np.zeros((2, 3)), [0], [True], np.zeros((2, 3)), np.zeros(2), 0)


def test_align_writes_the_pictures_and_show_renders_any_perturbation(tmp_path, capsys):
    import json

    from mjxgrip import cli

    out = tmp_path / "align"
    assert cli.main(["align", "smoke", "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    pics = m["pictures"]
    assert "skipped" not in pics
    assert pics["nominal"]["perturbation"] == [0.0, 0.0, 0.0]
    for kind, info in pics.items():
        assert (out / info["png"]).stat().st_size > 10_000, kind
    assert (out / pics["nominal"]["gif"]).stat().st_size > 10_000
    # every picked grasp is the grid row it names
    rows = (out / "outcomes.csv").read_text().splitlines()[1:]
    for info in pics.values():
        dx, dy, dt = (float(v) for v in rows[info["index"]].split(",")[:3])
        assert info["perturbation"] == pytest.approx(
            [dx * 1e-3, dy * 1e-3, math.radians(dt)], abs=1e-6
        )
    capsys.readouterr()
    shown = tmp_path / "shown"
    assert cli.main(["show", str(out), "--pert", "1,0,-4", "--out", str(shown)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["task_from"].endswith("metrics.json")
    assert res["perturbation"] == pytest.approx([1e-3, 0.0, math.radians(-4.0)])
    assert res["outcome"] in {"aligned", "misaligned"} | {s.name.lower() for s in grasp.Status}
    assert (shown / res["png"]).is_file() and (shown / res["gif"]).is_file()
    assert res["png"] == "grasp_+1.00mm_+0.00mm_-4.00deg.png"


@pytest.mark.parametrize(
    "argv,match",
    [
        (["--pert", "1,2"], "three numbers DX,DY,DTHETA"),
        (["--pert", "1,x,0"], "three numbers"),
        (["--pert", "1,inf,0"], "finite"),
    ],
)
def test_show_bad_perturbation_is_one_line(tmp_path, capsys, argv, match):
    from mjxgrip import cli

    assert cli.main(["show", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err


def test_show_of_a_folder_without_a_task_is_one_line(tmp_path, capsys):
    from mjxgrip import cli

    assert cli.main(["show", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "neither metrics.json" in err and "Traceback" not in err
    assert cli.main(["show", str(tmp_path / "nope")]) == 2
    assert "is not a folder" in capsys.readouterr().err


def test_show_renders_a_run_folder_from_its_final_design(tmp_path):
    import dataclasses

    from mjxgrip import export

    task = config.load_task("smoke")
    chosen = dataclasses.replace(task.finger, cutdepth_mm=3.0)
    export.write_design_toml(
        tmp_path / export.DESIGN_FILE, dataclasses.replace(task, finger=chosen)
    )
    res = align.show_report(tmp_path, (0.0, 0.0, 0.0), width=W, height=H, gif_frames=3)
    assert res["task_from"].endswith("final_design.toml")
    assert (tmp_path / "show" / res["png"]).is_file()
    assert (tmp_path / "show" / res["gif"]).is_file()
    assert align.load_run_folder(tmp_path)[0].finger == chosen
