"""The chosen design as files to take away: a config the tools load, a drawing, an STL in mm.

- `final_design.toml`: the run's task with the chosen `[finger]` and `[vision]` values, every key
  (`configdoc.task_to_toml`), so `mjxgrip align final_design.toml` and `mjxgrip run
  final_design.toml` load it as it is.
- `finger.png`: the initial and the chosen finger's cross-section (across the finger, y-z) and
  side profile (along it, x-z) with their dimensions (`finger_figure`).
- `finger_optimized_mm.stl`: the chosen finger (`geometry.finger_mesh`) in millimetres, the unit
  in the file name and in the STL header (`write_stl`).

Lengths in mm and angles in degrees, as in the config (FingerSpec keys).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from matplotlib.figure import Figure

from mjxgrip import geometry, render
from mjxgrip.config import InputError, TaskSpec, apply_overrides
from mjxgrip.configdoc import task_to_toml

__all__ = [
    "DESIGN_FILE",
    "FINGER_FIGURE",
    "STL_FILE",
    "design_task",
    "write_design_toml",
    "cross_section_mm",
    "side_profile_mm",
    "finger_figure",
    "write_stl",
    "write_design_files",
]

DESIGN_FILE = "final_design.toml"
FINGER_FIGURE = "finger.png"
STL_FILE = "finger_optimized_mm.stl"
_STL_UNITS = {"m": 1.0, "mm": 1e3}


def _scalar(params: geometry.FingerParams) -> geometry.FingerParams:
    """One design: a batch of one (leading axis 1) or scalar fields, as host floats."""
    values = {}
    for k, v in params._asdict().items():
        a = np.asarray(v, np.float64)
        if a.size != 1:
            raise InputError(f"one finger design is expected: field {k} has shape {a.shape}")
        values[k] = np.float32(a.reshape(()))
    return geometry.FingerParams(**values)


def design_task(task: TaskSpec, finger: geometry.FingerParams, theta_step_deg: float) -> TaskSpec:
    """`task` with the design `finger` (one design) and the vision rotation step in place."""
    spec = _scalar(finger).to_spec_dict()
    out = apply_overrides(
        task, {"finger": spec, "vision": {"theta_step_deg": float(theta_step_deg)}}
    )
    if out.part.kind == "mesh" and out.part.path and not Path(out.part.path).is_absolute():
        # the file is read from wherever the tools run: keep it pointing at the same mesh
        out = dataclasses.replace(
            out, part=dataclasses.replace(out.part, path=str(Path(out.part.path).resolve()))
        )
    return out


def write_design_toml(path: str | Path, task: TaskSpec, *, note: str = "") -> Path:
    """Write `task` (every key, with its unit and range as comments) as a config file that
    `mjxgrip.config.load_task` loads back as the same task."""
    head = [
        "# mjxgrip run: the final design. [finger] and [vision] hold the chosen design; the other",
        "# sections are the task the run ran. Load it as it is:",
        "#   mjxgrip align final_design.toml    mjxgrip run final_design.toml",
    ]
    head += [f"# {line}" for line in note.splitlines()]
    path = Path(path)
    path.write_text("\n".join(head) + "\n\n" + task_to_toml(task), encoding="utf-8")
    return path


def cross_section_mm(params: geometry.FingerParams, cut: str) -> np.ndarray:
    """The finger's outline across its length (the y-z plane, finger frame, mm): the blank
    depth x width with the groove in the grasping face z = 0; (N, 2) [y, z], closed."""
    p = _scalar(params)
    g = geometry.groove(p, cut, np)
    depth, width = float(p.depth) * 1e3, float(p.width) * 1e3
    b1, b2, d = float(g.b1) * 1e3, float(g.b2) * 1e3, float(g.d) * 1e3
    m1, m2 = b1 + d * math.tan(float(g.beta1)), b2 + d * math.tan(float(g.beta2))
    pts = [(-depth / 2, -width), (depth / 2, -width), (depth / 2, 0.0), (m2, 0.0)]
    if d > 0:
        pts += [(b2, -d), (-b1, -d)]
    pts += [(-m1, 0.0), (-depth / 2, 0.0), (-depth / 2, -width)]
    return np.asarray(pts)


def side_profile_mm(params: geometry.FingerParams) -> np.ndarray:
    """The finger's outline along its length (the x-z plane, mm): base x = 0 to tip x = length,
    grasping face z = 0, back face z = -width with the tip chamfer; (N, 2) [x, z], closed."""
    p = _scalar(params)
    c, x_c = geometry.chamfer_terms(p, np)
    length, width = float(p.length) * 1e3, float(p.width) * 1e3
    c, x_c = float(c) * 1e3, float(x_c) * 1e3
    return np.asarray(
        [(0.0, -width), (x_c, -width), (length, -width + c), (length, 0.0), (0.0, 0.0), (0, -width)]
    )


def _dimensions(params: geometry.FingerParams, cut: str) -> str:
    p = _scalar(params)
    g = geometry.groove(p, cut, np)
    d = float(g.d) * 1e3
    mouth = (
        float(g.b1)
        + float(g.b2)
        + float(g.d) * (math.tan(float(g.beta1)) + math.tan(float(g.beta2)))
    ) * 1e3
    text = (
        f"L {float(p.length) * 1e3:.2f} x W {float(p.width) * 1e3:.2f} x "
        f"D {float(p.depth) * 1e3:.2f} mm"
    )
    if d > 0:
        text += f"; groove {d:.2f} deep, {mouth:.2f} wide at the face"
    else:
        text += "; no groove"
    return text


def finger_figure(
    initial: geometry.FingerParams,
    chosen: geometry.FingerParams,
    cut: str,
    *,
    title: str = "finger: initial and chosen design",
):
    """A matplotlib Figure (object API) of the two designs: left the cross-section across the
    finger (y-z), right the side profile (x-z), mm, equal scales; the initial design dashed
    grey, the chosen one filled blue, each legend entry with its dimensions."""
    fig = Figure(figsize=(10.0, 4.6))
    ax_s, ax_p = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.0, 1.6]})
    styles = (
        ("initial", initial, {"color": "0.45", "ls": "--", "lw": 1.5}, False),
        ("chosen", chosen, {"color": "tab:blue", "lw": 2.0}, True),
    )
    for name, params, style, fill in styles:
        label = f"{name}: {_dimensions(params, cut)}"
        sec, prof = cross_section_mm(params, cut), side_profile_mm(params)
        ax_s.plot(sec[:, 0], sec[:, 1], label=label, **style)
        ax_p.plot(prof[:, 0], prof[:, 1], label=label, **style)
        if fill:
            ax_s.fill(sec[:, 0], sec[:, 1], color="tab:blue", alpha=0.2)
            ax_p.fill(prof[:, 0], prof[:, 1], color="tab:blue", alpha=0.2)
    # the chosen design's width (closing axis) and depth, drawn as dimension arrows
    p = _scalar(chosen)
    width, depth = float(p.width) * 1e3, float(p.depth) * 1e3
    arrow = {"arrowstyle": "<->", "color": "tab:blue", "lw": 1.0}
    ax_s.margins(0.2)  # room for the dimensions
    kw = {"arrowprops": arrow, "annotation_clip": False}
    ax_s.annotate("", (depth / 2 + 1.5, -width), (depth / 2 + 1.5, 0.0), **kw)
    ax_s.text(depth / 2 + 2.0, -width / 2, f"{width:.2f}", va="center", fontsize=8)
    ax_s.annotate("", (-depth / 2, -width - 1.5), (depth / 2, -width - 1.5), **kw)
    ax_s.text(0.0, -width - 2.0, f"{depth:.2f}", ha="center", va="top", fontsize=8)
    ax_s.set_title(f"cross-section across the finger ({cut} cut)", fontsize=9)
    ax_s.set_xlabel("y, lateral [mm]")
    ax_s.set_ylabel("z, closing axis [mm] (grasping face z = 0)")
    ax_p.set_title("side profile along the finger (tip chamfer on the back)", fontsize=9)
    ax_p.set_xlabel("x, base to tip [mm]")
    ax_p.set_ylabel("z, closing axis [mm]")
    for ax in (ax_s, ax_p):
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower center", bbox_to_anchor=(0.5, 1.08))
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def write_stl(
    params: geometry.FingerParams, cut: str, path: str | Path, *, units: str = "mm"
) -> Path:
    """`geometry.finger_mesh` as a binary STL in `units` ("mm" or "m"), the unit also stated in
    the 80-byte STL header (e.g. "mjxgrip finger (v cut), units: mm")."""
    if units not in _STL_UNITS:
        raise InputError(f"write_stl: units = {units!r} is not allowed: choose 'm' or 'mm'")
    mesh = geometry.finger_mesh(_scalar(params), cut).copy()
    mesh.apply_scale(_STL_UNITS[units])
    data = bytearray(trimesh.exchange.stl.export_stl(mesh))
    # binary STL: 80 header bytes (not starting with "solid", which marks ASCII STL), then data
    header = f"mjxgrip finger ({cut} cut), units: {units}".encode("ascii")[:80]
    data[:80] = header.ljust(80, b" ")
    path = Path(path)
    path.write_bytes(bytes(data))
    return path


def write_design_files(
    out_dir: str | Path,
    task: TaskSpec,
    initial: geometry.FingerParams,
    chosen: geometry.FingerParams,
    theta_step_deg: float,
    *,
    note: str = "",
    scene: Any = None,
    grasps: tuple[np.ndarray, Any] | None = None,
) -> dict[str, Any]:
    """`mjxgrip run`'s design files in `out_dir`: `final_design.toml` (`design_task`),
    `finger.png` (`finger_figure`) and `finger_optimized_mm.stl` (`write_stl`); with `scene`
    (the task's Scene) and `grasps` (Fig. 1's vision-error perturbations (N, 3) and the chosen
    design's outcomes over the grid's plane at dx = 0 and them, `workflow.plane_outcomes`) also
    the grasp pictures of the chosen design (`render.outcome_pictures`). Returns the names."""
    out = Path(out_dir)
    final_task = design_task(task, chosen, theta_step_deg)
    write_design_toml(out / DESIGN_FILE, final_task, note=note)
    write_stl(chosen, task.finger.cut, out / STL_FILE, units="mm")
    fig = finger_figure(initial, chosen, task.finger.cut)
    fig.savefig(out / FINGER_FIGURE, dpi=110)
    res: dict[str, Any] = {
        "design": DESIGN_FILE,
        "finger_figure": FINGER_FIGURE,
        "stl_mm": STL_FILE,
    }
    if scene is not None and grasps is not None:
        perts, nominal = render.plane_perturbations(task, grasps[0])
        res["pictures"] = render.outcome_pictures(
            scene, final_task, _scalar(chosen), perts, grasps[1], nominal, out, label="chosen: "
        )
    return res
