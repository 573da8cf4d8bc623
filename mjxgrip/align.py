"""`mjxgrip align`: the alignment capability of the task's finger over the perturbation grid
(`align_report`, with the grasp pictures of `mjxgrip.render`), and the part's symmetry check
(`symmetry_report`); `mjxgrip show`: one grasp of an align or run folder's finger rendered
(`show_report`, `load_run_folder`)."""

from __future__ import annotations

import json
import math
import time
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from mjxgrip import figures, geometry, grasp, render
from mjxgrip import scene as scene_lib
from mjxgrip._jax import host_jit
from mjxgrip.api import (
    check_perturb_mode,
    check_task,
    engine_label,
    resolve_engine,
    resolve_impl,
    task_part,
)
from mjxgrip.config import InputError, TaskSpec, apply_overrides, load_task, task_to_dict
from mjxgrip.files import check_writable_dir

__all__ = ["align_report", "load_run_folder", "show_report", "symmetry_report"]


def symmetry_report(task: TaskSpec, part: geometry.Part) -> dict[str, Any]:
    """The part's rotational symmetry as configured (`part.symmetry`) and as detected from its
    mesh (`geometry.detect_symmetry`); warns (UserWarning) when they differ, since the yaw check
    then either means nothing (a symmetric part checked as "none") or passes turned parts."""
    found, order = geometry.detect_symmetry(part.mesh)
    key, key_order = task.part.symmetry, task.part.symmetry_order
    out: dict[str, Any] = {
        "symmetry": key,
        "symmetry_order": key_order,
        "detected": found,
        "detected_order": order,
    }
    if (found, order) != (key, key_order):
        said = f"'n-fold' with part.symmetry_order = {order}" if found == "n-fold" else repr(found)
        out["note"] = (
            f"the part's mesh looks {said} about the vertical, but part.symmetry = {key!r}"
            + (f" (order {key_order})" if key == "n-fold" else "")
            + f": the yaw check works modulo the key; set part.symmetry = {found!r}"
            + (f" and part.symmetry_order = {order}" if found == "n-fold" else "")
            + " if the part's function has that symmetry too"
        )
        warnings.warn(out["note"], UserWarning, stacklevel=3)
    return out


def _align_pictures(task, sc, params, perts, outc, centre: int, out: Path) -> dict[str, Any]:
    """`render.outcome_pictures` of the grid: the nominal grasp, the worst aligned grasp and the
    most frequent failure (and a GIF of the nominal rollout)."""
    one = jax.tree_util.tree_map(lambda x: None if x is None else np.asarray(x)[0], outc)
    return render.outcome_pictures(sc, task, params, perts, one, centre, out)


def align_report(task: TaskSpec, out_dir: str | Path, *, progress: bool = True) -> dict[str, Any]:
    """`mjxgrip align`: the alignment capability of the task's finger over the perturbation grid.

    Writes into `out_dir`: `outcome_map.png` (fraction aligned over dx x dtheta with the
    capability box, outcome classes at dx = 0), `outcomes.csv` (every grid grasp),
    `metrics.json` (all metrics and the resolved config), `finger.stl` (mm), `grasp_nominal.png`,
    `grasp_worst_aligned.png`, `grasp_failure.png` (the end of the close and of the hold from two
    views, `mjxgrip.render`; those that exist) and `grasp_nominal.gif` (the rollout). With
    `finger.kind = "imprint"` the two fingers differ: `finger_left.stl` and `finger_right.stl`
    (mm, each in its finger frame) replace `finger.stl`, and metrics.json gains an "imprint"
    block (pieces, volumes, decomposition deviations per finger).

    Returns:
      The metrics dict written to metrics.json.
    """
    check_perturb_mode(task, "mjxgrip align")
    grasp.check_grid_centred(task.perturb)
    out = check_writable_dir(out_dir, "the output folder (--out)")
    params = geometry.FingerParams.from_spec(task.finger)
    imprint = task.finger.kind == "imprint"
    # an imprint finger has no cut-out parameters; its blank, jaw and force bounds still apply
    geometry.check_finger_params(params, "flat" if imprint else task.finger.cut)
    engine = resolve_engine(task)
    part = task_part(task.part)
    check_task(task, part)  # before any simulation
    symmetry = symmetry_report(task, part)
    if imprint:
        sc, fingers = scene_lib.build_imprint_scene(task, part)
    else:
        sc = scene_lib.build_scene(task, part)
    perts, shape = grasp.grid_perturbations(task.perturb)
    centre = grasp.grid_centre(shape)
    batch = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], params)
    t0 = time.perf_counter()
    bar = tqdm(
        total=len(perts), desc=f"grasps ({engine_label(task)})", unit="grasp", disable=not progress
    )
    if engine == "c":
        snaps = grasp.simulate_c(
            sc,
            task,
            batch,
            perts,
            num_threads=task.engine.num_threads,
            chunk=256,
            progress=bar.update,
        )
    else:
        impl = resolve_impl(task)
        mx = grasp.put_model(sc.model, impl)
        bm, axes = scene_lib.apply_designs_mjx(mx, sc, jax.tree_util.tree_map(jnp.asarray, batch))
        chunk = 8192
        d0 = grasp.make_template_data(sc.model, impl, min(chunk, len(perts)))
        fn = jax.jit(lambda m, p: grasp.simulate_mjx(m, axes, sc, task, p, data=d0))
        parts = []
        for s in range(0, len(perts), chunk):
            p = perts[s : s + chunk]
            pad = chunk - len(p) if len(perts) > chunk else 0
            res = fn(bm, jnp.asarray(np.concatenate([p, np.zeros((pad, 3), np.float32)])))
            num = len(p)
            parts.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[:, :num], res))  # noqa: B023
            bar.update(len(p))
        snaps = grasp.Snapshots(*(np.concatenate(xs, axis=1) for xs in zip(*parts, strict=True)))
    bar.close()
    sim_s = time.perf_counter() - t0
    outc = grasp.classify_host(sc, task, snaps, batch.stroke, nominal=centre)
    axial = task.part.symmetry == "axial"
    am = host_jit(grasp.alignment_metrics, static_argnames="ignore_yaw")(
        outc, perts, ignore_yaw=axial
    )
    box = host_jit(grasp.capability_box, static_argnums=1)(
        outc.aligned.reshape((1,) + shape), task.perturb
    )[0]
    tie_widths, tied = host_jit(grasp.capability_box_ties, static_argnums=1)(
        outc.aligned.reshape((1,) + shape), task.perturb
    )
    ties = np.asarray(tie_widths)[np.asarray(tied)[0]]
    status = np.asarray(outc.status)[0]
    counts = {s.name.lower(): int((status == s).sum()) for s in grasp.Status}
    blank = float(params.length * params.width * params.depth)
    metrics = {
        "engine": engine,
        "engine_label": engine_label(task),
        "num_grasps": int(len(perts)),
        "simulation_s": sim_s,
        "success_rate": float(am.success_rate[0]),
        "alignment_rate": float(am.alignment_rate[0]),
        "variance_alignment": float(am.variance_alignment[0]),
        "sigma_pos_mm": float(am.sigma_pos_m[0]) * 1e3,
        "sigma_ang_deg": math.degrees(float(am.sigma_ang_rad[0])),
        "capability_box": {
            "dx_mm": float(box[0]) * 1e3,
            "dy_mm": float(box[1]) * 1e3,
            "dtheta_deg": math.degrees(float(box[2])),
        },
        # every box of the maximal normalized volume, best first (the first is capability_box):
        # ties go to the largest smallest normalized half-width, then dx, dy, dtheta
        "capability_box_ties": [
            {
                "dx_mm": float(w[0]) * 1e3,
                "dy_mm": float(w[1]) * 1e3,
                "dtheta_deg": math.degrees(w[2]),
            }
            for w in ties
        ],
        "status_counts": counts,
        "symmetry": symmetry,
        "nominal_in_hand": {
            "x_mm": float(outc.in_hand[0, centre, 0]) * 1e3,
            "y_mm": float(outc.in_hand[0, centre, 1]) * 1e3,
            "theta_deg": math.degrees(float(outc.in_hand[0, centre, 2])),
        },
        "finger": {
            "volume_mm3": float(geometry.finger_volume(params, task.finger.cut)) * 1e9,
            "volume_index": float(geometry.volume_index(params, task.finger.cut, 2 * blank)),
            "stress_index": float(
                geometry.stress_index(params, task.finger.cut, task.align.stress_limit_mpa * 1e6)
            ),
        },
        "config": task_to_dict(task),
    }
    if imprint:
        metrics["finger"], metrics["imprint"] = scene_lib.imprint_metrics(task, fingers)
    metrics["pictures"] = _align_pictures(task, sc, params, perts, outc, centre, out)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    err = np.asarray(outc.error)[0]
    tilt = np.asarray(outc.tilt_rad)[0]
    # the part's height in the hand at the end of the hold (part origin - the hand's grasp
    # height, grasp.in_hand_host's 4th component) and its change against the nominal grasp
    z_hold = np.asarray(grasp.in_hand_host(sc, task, np.asarray(snaps.qpos_hold, np.float32)))[
        0, :, 3
    ]
    err_z = np.asarray(outc.err_z)[0]  # its change against the nominal grasp
    rows = [
        "dx_mm,dy_mm,dtheta_deg,status,aligned,err_x_mm,err_y_mm,err_theta_deg,err_tilt_deg,"
        "err_z_mm,z_in_hand_mm"
    ]
    for i, (p, s, a, e) in enumerate(
        zip(perts, status, np.asarray(outc.aligned)[0], err, strict=True)
    ):
        rows.append(
            f"{p[0] * 1e3:.4f},{p[1] * 1e3:.4f},{math.degrees(p[2]):.4f},"
            f"{grasp.Status(int(s)).name.lower()},{int(a)},{e[0] * 1e3:.4f},"
            f"{e[1] * 1e3:.4f},{math.degrees(e[2]):.4f},{math.degrees(tilt[i]):.4f},"
            f"{err_z[i] * 1e3:.4f},{z_hold[i] * 1e3:.4f}"
        )
    (out / "outcomes.csv").write_text("\n".join(rows) + "\n")
    figures.outcome_map(
        out / "outcome_map.png",
        np.asarray(outc.aligned)[0],
        status,
        shape,
        grasp.grid_axes(task.perturb),
        box,
        grasp.Status,
        f"{'imprint' if imprint else task.finger.cut} finger: aligned "
        f"{metrics['alignment_rate']:.1%}, box "
        f"+-{box[0] * 1e3:.1f} mm x +-{box[1] * 1e3:.1f} mm x +-{math.degrees(box[2]):.1f} deg",
    )
    if imprint:
        scene_lib.export_imprint_stls(fingers, out, units="mm")
    else:
        geometry.export_finger_stl(params, task.finger.cut, out / "finger.stl", units="mm")
    return metrics


def load_run_folder(run_dir: str | Path) -> tuple[TaskSpec, str]:
    """The task of an `mjxgrip align` folder (its metrics.json "config") or of an `mjxgrip run`
    folder (its final_design.toml: the run's task with the chosen design), and which file it
    came from.

    Raises:
      InputError: not a folder, or neither file there, or a file that does not parse.
    """
    folder = Path(run_dir)
    if not folder.is_dir():
        raise InputError(f"{str(folder)!r} is not a folder (an `mjxgrip align` or `run` output)")
    metrics, design = folder / "metrics.json", folder / "final_design.toml"
    if metrics.is_file():
        try:
            config = json.loads(metrics.read_text(encoding="utf-8"))["config"]
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(
                f"{metrics} holds no readable 'config' ({type(e).__name__}: {e})"
            ) from None
        return apply_overrides(TaskSpec(), config), str(metrics)
    if design.is_file():
        return load_task(design), str(design)
    raise InputError(
        f"{str(folder)!r} holds neither metrics.json (`mjxgrip align`) nor final_design.toml "
        "(`mjxgrip run`)"
    )


def show_report(
    run_dir: str | Path,
    perturbation: Any = (0.0, 0.0, 0.0),
    out_dir: str | Path | None = None,
    **kw: Any,
) -> dict[str, Any]:
    """`mjxgrip show`: render one grasp of the finger of an align or run folder.

    Simulates the nominal grasp and `perturbation` (C MuJoCo, for the outcome), then renders the
    perturbed one (`render.grasp_pictures`: `grasp_<dx>_<dy>_<dtheta>.png` and `.gif`).

    Args:
      run_dir: an `mjxgrip align` or `mjxgrip run` folder (`load_run_folder`).
      perturbation: (3,) [dx_m, dy_m, dtheta_rad].
      out_dir: where the pictures go (default `run_dir/show`).
      **kw: passed to `render.grasp_pictures` (width, height, gif_frames, ...).

    Returns:
      {"task_from", "outcome", "error", "png", "gif", "perturbation"}.
    """
    task, source = load_run_folder(run_dir)
    pert = render.check_perturbation(perturbation)
    out = check_writable_dir(Path(run_dir) / "show" if out_dir is None else out_dir, "--out")
    part = task_part(task.part)
    if task.finger.kind == "imprint":
        sc, _ = scene_lib.build_imprint_scene(task, part)
    else:
        sc = scene_lib.build_scene(task, part)
    params = geometry.FingerParams.from_spec(task.finger)
    batch = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], params)
    perts = np.stack([np.zeros(3), pert])
    snaps = grasp.simulate_c(sc, task, batch, perts, num_threads=task.engine.num_threads)
    outc = grasp.classify_host(sc, task, snaps, batch.stroke, nominal=0)
    status = int(np.asarray(outc.status)[0, 1])
    aligned = bool(np.asarray(outc.aligned)[0, 1])
    outcome = "aligned" if aligned else grasp.Status(status).name.lower()
    if outcome == "success":
        outcome = "misaligned"
    err = np.asarray(outc.error)[0, 1]
    dx_mm, dy_mm, dt_deg = pert[0] * 1e3, pert[1] * 1e3, math.degrees(pert[2])
    stem = f"grasp_{dx_mm:+.2f}mm_{dy_mm:+.2f}mm_{dt_deg:+.2f}deg"
    res = render.grasp_pictures(
        sc,
        task,
        params,
        pert,
        out,
        stem,
        title=f"{outcome}: in-hand error x {err[0] * 1e3:+.2f} mm, y {err[1] * 1e3:+.2f} mm, "
        f"theta {math.degrees(err[2]):+.2f} deg",
        gif=True,
        **kw,
    )
    return {
        "task_from": source,
        "outcome": outcome,
        "error": {
            "x_mm": float(err[0]) * 1e3,
            "y_mm": float(err[1]) * 1e3,
            "theta_deg": math.degrees(float(err[2])),
        },
        "out": str(out),
        **res,
    }
