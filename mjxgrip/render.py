"""Pictures of grasps: MuJoCo's own renderer (`mujoco.Renderer`) on the model that was simulated.

A picture replays one C MuJoCo rollout of one design: the design's MjModel
(`scene.apply_design_c`, the model `grasp.simulate_c` rolls out), its start state
(`grasp.start_state`) and the open-loop controls (`grasp.control_schedule`), stepped with
`mujoco.mj_step`; the frames wanted are rendered from the states on the way. Only colours differ
from the simulated model (`render_model`: the part orange, the fingers blue, a brighter
headlight), which the physics does not read.

Rendering needs an OpenGL context: headless, set `MUJOCO_GL=egl` (or `osmesa`) before MuJoCo is
first imported; the `mjxgrip` command does (its entry point), library code takes a ready model.

Images are uint8 RGB, (H, W, 3), as `mujoco.Renderer.render` returns them. Perturbations are
[dx_m, dy_m, dtheta_rad], as in `mjxgrip.grasp`.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from matplotlib.figure import Figure
from PIL import Image

from mjxgrip import geometry, grasp
from mjxgrip import scene as scene_lib
from mjxgrip.config import InputError, TaskSpec

__all__ = [
    "PART_RGBA",
    "FINGER_RGBA",
    "VIEWS",
    "View",
    "check_perturbation",
    "render_model",
    "phase_end_steps",
    "replay",
    "camera",
    "camera_frame",
    "project",
    "render_states",
    "grasp_sheet",
    "write_gif",
    "pick_grasps",
    "grasp_pictures",
    "design_pictures",
    "plane_perturbations",
    "outcome_pictures",
]

PART_RGBA = (0.95, 0.45, 0.05, 1.0)  # orange: no other geom has a red channel this far above blue
FINGER_RGBA = (0.15, 0.35, 0.85, 1.0)
TABLE_RGBA = (0.82, 0.82, 0.8, 1.0)


@dataclasses.dataclass(frozen=True)
class View:
    """A free camera looking at the grasp: MuJoCo's azimuth (deg, about +z from +x) and elevation
    (deg, negative looks down); the distance is `distance_factor` x the scene's size."""

    name: str
    azimuth_deg: float
    elevation_deg: float
    distance_factor: float = 2.2
    caption: str = ""


# "front": the line of sight across the closing axis (world x runs left to right in the image),
# so both jaws and the part between them show: seen along the closing axis itself, the near
# finger hides the part. "oblique": from above, into the gap between the jaws.
VIEWS = (
    View("front", 90.0, -12.0, caption="across the closing axis (x: left to right)"),
    View("oblique", 125.0, -55.0, distance_factor=2.8, caption="oblique, from above"),
)


def render_model(scene: scene_lib.Scene, params: geometry.FingerParams) -> mujoco.MjModel:
    """The design's C MjModel (`scene.apply_design_c`: the model `grasp.simulate_c` rolls out)
    with render colours: part `PART_RGBA`, fingers `FINGER_RGBA`, table `TABLE_RGBA`; only
    visual fields change (geom_rgba, the headlight), which the physics never reads."""
    m = scene_lib.apply_design_c(scene, params)
    part_geoms = np.flatnonzero(m.geom_bodyid == scene.part_body_id)
    m.geom_rgba[part_geoms] = PART_RGBA
    m.geom_rgba[list(scene.finger_geom_ids[0] + scene.finger_geom_ids[1])] = FINGER_RGBA
    m.geom_rgba[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")] = TABLE_RGBA
    m.vis.headlight.ambient[:] = 0.35
    m.vis.headlight.diffuse[:] = 0.65
    return m


def phase_end_steps(task: TaskSpec) -> dict[str, int]:
    """The step index (into `grasp.control_schedule`) that ends each phase: the states
    `grasp.Snapshots` records (qpos_close, qpos_lift, qpos_hold)."""
    close, lift, hold = grasp.phase_ends(task)
    return {"close": close, "lift": lift, "hold": hold}


def check_perturbation(perturbation: Any) -> np.ndarray:
    p = np.asarray(perturbation, np.float64)
    if p.shape != (3,) or not np.isfinite(p).all():
        raise InputError(
            f"a perturbation is 3 finite numbers [dx_m, dy_m, dtheta_rad], got {perturbation!r}"
        )
    return p


def replay(
    model: mujoco.MjModel,
    scene: scene_lib.Scene,
    task: TaskSpec,
    params: geometry.FingerParams,
    perturbation: Any,
    steps: Sequence[int],
) -> np.ndarray:
    """Re-run one C MuJoCo rollout with `mujoco.mj_step`, as `grasp.simulate_c` does.

    Args:
      model: the design's model (`render_model` or `scene.apply_design_c`).
      scene: the Scene it was made from.
      task: the task (schedule).
      params: the design, unbatched FingerParams (its start state: `grasp.start_state`).
      perturbation: (3,) [dx_m, dy_m, dtheta_rad].
      steps: step indices into `grasp.control_schedule(task)`; the state after each is kept.

    Returns:
      qpos after each of `steps`, (len(steps), nq) float64.
    """
    p = check_perturbation(perturbation)
    ctrl = grasp.control_schedule(task).astype(np.float64)
    steps = [int(s) for s in steps]
    bad = [s for s in steps if not 0 <= s < len(ctrl)]
    if bad:
        raise InputError(f"replay: steps {bad} are outside the schedule's 0..{len(ctrl) - 1}")
    qpos0, act0, _ = grasp.start_state(scene, params, p[None])
    d = mujoco.MjData(model)
    d.qpos[:] = qpos0[0]
    d.act[:] = act0[0]
    at: dict[int, list[int]] = {}
    for i, s in enumerate(steps):
        at.setdefault(s, []).append(i)
    out = np.empty((len(steps), model.nq))
    for t in range(max(steps, default=-1) + 1):
        d.ctrl[:] = ctrl[t]
        mujoco.mj_step(model, d)
        for i in at.get(t, ()):
            out[i] = d.qpos
    return out


def _scene_size_m(scene: scene_lib.Scene, params: geometry.FingerParams) -> float:
    opening = float(np.asarray(params.jawdist) + np.asarray(params.stroke))
    return max(2 * scene.part_half_length_m, float(np.asarray(params.length)), 0.3 * opening)


def camera(
    scene: scene_lib.Scene,
    params: geometry.FingerParams,
    qpos: np.ndarray,
    view: View,
) -> mujoco.MjvCamera:
    """A free camera for `view`, looking at the jaws' grasp point (it follows the hand's lift):
    the hand's grasp height plus half the part's height, on the hand axis."""
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    lift = float(qpos[scene.lift_qpos_adr])
    hand_z = float(scene.model.body_pos[scene.model.body("hand").id][2])
    cam.lookat[:] = (0.0, 0.0, hand_z + lift + scene.part_height_m / 2)
    cam.distance = view.distance_factor * _scene_size_m(scene, params)
    cam.azimuth = view.azimuth_deg
    cam.elevation = view.elevation_deg
    return cam


def camera_frame(cam: mujoco.MjvCamera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A free camera's position, forward and up unit vectors (world), from its lookat, distance,
    azimuth and elevation: forward = (cos el cos az, cos el sin az, sin el), up = (-sin el cos az,
    -sin el sin az, cos el), position = lookat - distance * forward (MuJoCo's convention)."""
    az, el = math.radians(cam.azimuth), math.radians(cam.elevation)
    forward = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    up = np.array([-math.sin(el) * math.cos(az), -math.sin(el) * math.sin(az), math.cos(el)])
    pos = np.asarray(cam.lookat, np.float64) - cam.distance * forward
    return pos, forward, up


def project(
    points: np.ndarray, cam: mujoco.MjvCamera, width: int, height: int, fovy_deg: float
) -> np.ndarray:
    """Pinhole projection of world points (N, 3) (m) into a (height, width) image of `cam` with
    vertical field of view `fovy_deg` (the model's `vis.global_.fovy`): (N, 2) [column, row]
    in pixels, (0, 0) the top-left pixel's corner."""
    pos, forward, up = camera_frame(cam)
    right = np.cross(forward, up)
    rel = np.asarray(points, np.float64).reshape(-1, 3) - pos
    depth = rel @ forward
    focal = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
    col = width / 2 + focal * (rel @ right) / depth
    row = height / 2 - focal * (rel @ up) / depth
    return np.stack([col, row], -1)


def render_states(
    model: mujoco.MjModel,
    scene: scene_lib.Scene,
    params: geometry.FingerParams,
    qpos: np.ndarray,
    views: Sequence[View] = VIEWS,
    *,
    width: int = 480,
    height: int = 360,
) -> np.ndarray:
    """Render states (N, nq) from each view: (N, len(views), height, width, 3) uint8.

    Raises:
      InputError: an image larger than the model's offscreen buffer (640 x 480 by default).
    """
    g = model.vis.global_
    if not (0 < width <= g.offwidth and 0 < height <= g.offheight):
        raise InputError(
            f"render size {width}x{height} is outside 1..{g.offwidth} x 1..{g.offheight} "
            "(the model's offscreen buffer)"
        )
    qpos = np.asarray(qpos, np.float64).reshape(-1, model.nq)
    out = np.empty((len(qpos), len(views), height, width, 3), np.uint8)
    d = mujoco.MjData(model)
    with mujoco.Renderer(model, height, width) as renderer:
        for i, q in enumerate(qpos):
            d.qpos[:] = q
            mujoco.mj_forward(model, d)
            for j, view in enumerate(views):
                renderer.update_scene(d, camera(scene, params, q, view))
                out[i, j] = renderer.render()
    return out


def _pert_text(p: np.ndarray) -> str:
    return f"dx {p[0] * 1e3:+.2f} mm, dy {p[1] * 1e3:+.2f} mm, dtheta {math.degrees(p[2]):+.2f} deg"


def grasp_sheet(
    images: np.ndarray,
    phases: Sequence[str],
    views: Sequence[View],
    title: str,
):
    """A matplotlib Figure (object API) of `images` (len(phases), len(views), H, W, 3): one row
    per phase ("end of the close", ...), one column per view, each panel titled."""
    rows, cols = len(phases), len(views)
    h, w = images.shape[2:4]
    fig = Figure(figsize=(3.2 * cols * w / h + 0.2, 3.2 * rows + 0.6))
    axes = fig.subplots(rows, cols, squeeze=False)
    for i, phase in enumerate(phases):
        for j, view in enumerate(views):
            ax = axes[i][j]
            ax.imshow(images[i, j])
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"end of the {phase}: {view.caption or view.name}", fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


def write_gif(frames: np.ndarray, path: str | Path, *, fps: float = 12.0) -> Path:
    """An animated GIF (Pillow) of frames (N, H, W, 3) uint8, looping."""
    frames = np.asarray(frames, np.uint8)
    if frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
        raise InputError(f"write_gif: frames must be (N, H, W, 3), got shape {frames.shape}")
    images = [Image.fromarray(f) for f in frames]
    path = Path(path)
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0
    )
    return path


def _normalized(values: np.ndarray, scale: np.ndarray) -> np.ndarray:
    return np.abs(np.asarray(values, np.float64)) / np.asarray(scale, np.float64)


def pick_grasps(
    task: TaskSpec,
    perturbations: np.ndarray,
    status: np.ndarray,
    aligned: np.ndarray,
    error: np.ndarray,
    tilt_rad: np.ndarray,
    nominal: int,
) -> dict[str, dict[str, Any]]:
    """The grasps worth a picture, from the outcomes of one design over its grasps (P,).

    - "nominal": grasp `nominal` (the grid's centre).
    - "worst_aligned": the aligned grasp with the largest error relative to its tolerance (the
      largest of |err_x| / tol_x, |err_y| / tol_y, |err_theta| / tol_theta, tilt / tol_tilt).
    - "failure": of the most frequent way of not aligning (a `grasp.Status`, or "misaligned" for
      a success outside the tolerances), the grasp with the mildest perturbation (the smallest
      largest |perturbation| / the grid's half-range).
    A kind with no grasp (nothing aligned, nothing failed) is left out.

    Returns:
      {kind: {"index": i, "perturbation": [dx_m, dy_m, dtheta_rad], "outcome": name, ...}}.
    """
    perts = np.asarray(perturbations, np.float64).reshape(-1, 3)
    status, aligned = np.asarray(status).reshape(-1), np.asarray(aligned, bool).reshape(-1)
    n = len(perts)
    if not (len(status) == len(aligned) == n and 0 <= nominal < n):
        raise InputError(
            f"pick_grasps: {n} perturbations, {len(status)} statuses, {len(aligned)} aligned "
            f"flags and nominal index {nominal}: they must agree"
        )
    al = task.align
    tol = np.array([al.tol_x_mm * 1e-3, al.tol_y_mm * 1e-3, math.radians(al.tol_theta_deg)])
    rel = np.concatenate(
        [
            _normalized(error, tol).reshape(n, 3),
            _normalized(tilt_rad, math.radians(al.tol_tilt_deg)).reshape(n, 1),
        ],
        axis=1,
    ).max(1)
    names = np.array(
        [
            "misaligned" if s == grasp.Status.SUCCESS else grasp.Status(int(s)).name.lower()
            for s in status
        ]
    )
    names[aligned] = "aligned"

    def entry(i: int, **extra) -> dict[str, Any]:
        return {
            "index": int(i),
            "perturbation": [float(v) for v in perts[i]],
            "outcome": str(names[i]),
            **extra,
        }

    picked = {"nominal": entry(nominal)}
    if aligned.any():
        i = int(np.flatnonzero(aligned)[np.argmax(rel[aligned])])
        picked["worst_aligned"] = entry(i, error_over_tolerance=float(rel[i]))
    failed = np.flatnonzero(~aligned)
    if len(failed):
        kinds, counts = np.unique(names[failed], return_counts=True)
        kind = kinds[np.argmax(counts)]
        of_kind = failed[names[failed] == kind]
        half = np.abs(perts).max(0)
        half[half == 0] = 1.0
        rel_p = _normalized(perts[of_kind], half)
        # the smallest largest relative displacement; of those, the smallest sum
        i = int(of_kind[np.lexsort((rel_p.sum(1), rel_p.max(1)))[0]])
        picked["failure"] = entry(i, count=int(counts.max()), of=int(len(failed)))
    return picked


def grasp_pictures(
    scene: scene_lib.Scene,
    task: TaskSpec,
    params: geometry.FingerParams,
    perturbation: Any,
    out_dir: str | Path,
    stem: str,
    *,
    title: str = "",
    views: Sequence[View] = VIEWS,
    width: int = 480,
    height: int = 360,
    gif: bool = False,
    gif_frames: int = 40,
    gif_size: tuple[int, int] = (320, 240),
) -> dict[str, Any]:
    """Render one grasp: `{stem}.png`, the end of the close and of the hold from each view, and
    with `gif` `{stem}.gif`, the whole rollout (`gif_frames` frames of `gif_size` (width, height)
    from the first view).

    Args:
      scene, task: the scene and task that were simulated.
      params: the design, unbatched FingerParams.
      perturbation: (3,) [dx_m, dy_m, dtheta_rad].
      out_dir: an existing folder.
      stem: the file names' stem.
      title: heads the sheet (the perturbation is added).

    Returns:
      {"png": file name, "gif": file name or None, "perturbation": [dx_m, dy_m, dtheta_rad]}.
    """
    p = check_perturbation(perturbation)
    out = Path(out_dir)
    model = render_model(scene, params)
    ends = phase_end_steps(task)
    phases = ("close", "hold")
    total = len(grasp.control_schedule(task))
    clip = np.unique(np.linspace(0, total - 1, max(2, gif_frames)).round().astype(int))
    steps = [ends[k] for k in phases] + (list(clip) if gif else [])
    qpos = replay(model, scene, task, params, p, steps)
    stills = render_states(model, scene, params, qpos[:2], views, width=width, height=height)
    fig = grasp_sheet(stills, phases, views, (title + "\n" if title else "") + _pert_text(p))
    png = out / f"{stem}.png"
    fig.savefig(png, dpi=100)
    res: dict[str, Any] = {"png": png.name, "gif": None, "perturbation": [float(v) for v in p]}
    if gif:
        gw, gh = gif_size
        frames = render_states(model, scene, params, qpos[2:], views[:1], width=gw, height=gh)
        res["gif"] = write_gif(frames[:, 0], out / f"{stem}.gif").name
    return res


def design_pictures(
    scene: scene_lib.Scene,
    task: TaskSpec,
    params: geometry.FingerParams,
    picked: dict[str, dict[str, Any]],
    out_dir: str | Path,
    *,
    label: str = "",
    gif: str | None = "nominal",
    **kw: Any,
) -> dict[str, Any]:
    """`grasp_pictures` of each grasp `pick_grasps` picked, as `grasp_{kind}.png` (and
    `grasp_{gif}.gif` of that kind's rollout); returns `picked` with the file names added."""
    titles = {
        "nominal": "nominal grasp",
        "worst_aligned": "worst aligned grasp",
        "failure": "most frequent failure",
    }
    out = {}
    for kind, info in picked.items():
        title = f"{label}{titles.get(kind, kind)}: {info['outcome']}"
        if kind == "failure":
            title += f" ({info['count']} of {info['of']} failed grasps fail this way)"
        res = grasp_pictures(
            scene,
            task,
            params,
            info["perturbation"],
            out_dir,
            f"grasp_{kind}",
            title=title,
            gif=kind == gif,
            **kw,
        )
        out[kind] = {**info, **res}
    return out


def plane_perturbations(task: TaskSpec, extra: np.ndarray) -> tuple[np.ndarray, int]:
    """The grasps of `mjxgrip run`'s Fig. 1 (`workflow.plane_outcomes`), in its order: the grid's
    plane at the centre's dx, then `extra` (N, 3); and the index of the nominal grasp."""
    grid, (nx, ny, nt) = grasp.grid_perturbations(task.perturb)
    plane = grid.reshape(nx, ny * nt, 3)[nx // 2]
    centre = grasp.grid_centre((nx, ny, nt)) - (nx // 2) * ny * nt
    return np.concatenate([plane, np.asarray(extra, np.float32).reshape(-1, 3)]), int(centre)


def outcome_pictures(
    scene: scene_lib.Scene,
    task: TaskSpec,
    params: geometry.FingerParams,
    perturbations: np.ndarray,
    outcomes: grasp.Outcomes,
    nominal: int,
    out_dir: str | Path,
    *,
    label: str = "",
) -> dict[str, Any]:
    """`pick_grasps` over one design's `outcomes` (leading shape (P,)) and `design_pictures` of
    them. Without an OpenGL context (headless without `MUJOCO_GL=egl`) the pictures are skipped
    with a UserWarning, and the dict says so: a report's numbers do not depend on them."""
    picked = pick_grasps(
        task,
        perturbations,
        np.asarray(outcomes.status),
        np.asarray(outcomes.aligned),
        np.asarray(outcomes.error),
        np.asarray(outcomes.tilt_rad),
        nominal,
    )
    try:
        return design_pictures(scene, task, params, picked, out_dir, label=label)
    except Exception as e:  # noqa: BLE001 - mujoco.Renderer raises plain Exceptions without GL
        msg = f"grasp pictures skipped: MuJoCo could not render ({type(e).__name__}: {e})"
        warnings.warn(msg + "; set MUJOCO_GL=egl (or osmesa) headless", UserWarning, stacklevel=2)
        return {"skipped": msg, **picked}
