"""The report figures a person reads: Fig. 1 (vision errors on the capability region) and Fig. 3
(vision runtime and angle error against the rotation quantization), one implementation each.

Each `*_figure` function builds and returns a `matplotlib.figure.Figure` (the object API: no
pyplot state, safe in the report threads), so tests read back its axes, labels and legend; the
caller saves it. Perturbations are [dx_m, dy_m, dtheta_rad]; the figures show mm and degrees.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["fig1_figure", "fig3_figure", "readable_log_axis"]


def readable_log_axis(axis: Any) -> None:
    """Plain tick labels at 1, 2 and 5 per decade on a log axis, no minor labels: the default
    labels every minor tick of a short range in scientific notation, and they overlap."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0), numticks=12))
    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(NullFormatter())


def fig1_figure(
    ys_m: np.ndarray,
    ts_rad: np.ndarray,
    aligned_plane: np.ndarray,
    vis: np.ndarray,
    vis_aligned: np.ndarray,
    title: str,
) -> tuple[Any, dict[str, Any]]:
    """Fig. 1: the vision-error grasps on the alignment map of the grid's plane at dx = 0.

    Args:
      ys_m, ts_rad: the grid's dy (m) and dtheta (rad) axes, (ny,) and (nt,).
      aligned_plane: (ny, nt) bool, the plane's grasps aligned.
      vis: (N, 3) the vision errors as grasp perturbations.
      vis_aligned: (N,) bool, those grasps aligned.
      title: the figure's title (the count of points outside the grid is added).

    The axes are limited to the grid; a point outside it is drawn on the edge it crossed (an
    open marker) and counted in the legend and the title.

    Returns:
      (the Figure, {"compensation_rate_plotted", "num_points", "num_outside_grid"}).
    """
    from matplotlib.colors import ListedColormap
    from matplotlib.figure import Figure

    ys_mm, ts_deg = np.asarray(ys_m) * 1e3, np.degrees(np.asarray(ts_rad))
    dy = (ys_mm[1] - ys_mm[0]) / 2 if len(ys_mm) > 1 else 0.5
    dt = (ts_deg[1] - ts_deg[0]) / 2 if len(ts_deg) > 1 else 0.5
    x_lim = (float(ts_deg[0] - dt), float(ts_deg[-1] + dt))
    y_lim = (float(ys_mm[0] - dy), float(ys_mm[-1] + dy))
    fig = Figure(figsize=(7.5, 5.2))
    ax = fig.subplots()
    cmap = ListedColormap(["#f4d6cc", "#9ecae1"])  # not aligned, aligned
    im = ax.imshow(
        np.asarray(aligned_plane, float),
        origin="lower",
        aspect="auto",
        cmap=cmap,
        vmin=0,
        vmax=1,
        extent=[*x_lim, *y_lim],
        interpolation="nearest",
    )
    bar = fig.colorbar(im, ax=ax, ticks=[0.25, 0.75])
    bar.ax.set_yticklabels(["not aligned", "aligned"])
    bar.set_label("grid grasp at dx = 0 (C MuJoCo rollout)")
    x, y = np.degrees(np.asarray(vis)[:, 2]), np.asarray(vis)[:, 1] * 1e3
    va = np.asarray(vis_aligned, bool)
    outside = (x < x_lim[0]) | (x > x_lim[1]) | (y < y_lim[0]) | (y > y_lim[1])
    xc, yc = np.clip(x, *x_lim), np.clip(y, *y_lim)
    n_out = int(outside.sum())
    for ok, colour, name in ((True, "tab:blue", "aligned"), (False, "black", "not aligned")):
        sel = (va == ok) & ~outside
        ax.scatter(
            x[sel],
            y[sel],
            s=10,
            c=colour,
            alpha=0.7,
            label=f"vision-error grasp, {name} ({int((va == ok).sum())})",
        )
    if n_out:
        ax.scatter(
            xc[outside],
            yc[outside],
            s=30,
            facecolors="none",
            edgecolors="tab:red",
            label=f"outside the grid: {n_out} of {len(x)}, drawn on its edge",
        )
    ax.set_xlim(*x_lim)
    ax.set_ylim(*y_lim)
    ax.set_xlabel("perturbation dtheta [deg]")
    ax.set_ylabel("perturbation dy (lateral) [mm]")
    ax.set_title(f"{title}\n{len(x)} vision-error grasps, {n_out} outside the grid", fontsize=9)
    ax.legend(fontsize=7, loc="upper right", framealpha=0.85)
    fig.tight_layout()
    info = {
        "compensation_rate_plotted": float(va.mean()) if len(va) else float("nan"),
        "num_points": int(len(x)),
        "num_outside_grid": n_out,
    }
    return fig, info


def fig3_figure(
    steps_deg: Sequence[float],
    runtime_ms: Sequence[tuple[str, Sequence[float]]],
    angle_std_deg: Sequence[tuple[str, Sequence[float]]],
    *,
    title: str,
    marks: Sequence[tuple[str, float]] = (),
    gross_rate: Sequence[float] | None = None,
    log_runtime: bool = False,
):
    """Fig. 3: runtime (left axis) and angle-error std (right axis) against the rotation
    quantization step (log x axis, plain tick labels: `readable_log_axis`).

    Args:
      steps_deg: the rotation steps (deg), (S,).
      runtime_ms: [(label, (S,) ms)], one curve each.
      angle_std_deg: [(label, (S,) deg)], one curve each; "step / sqrt(12)" is drawn beside.
      title: the title.
      marks: [(label, step deg)] designs to mark with a vertical line.
      gross_rate: (S,) the gross-failure rate (excluded from the stds), annotated where > 0.
      log_runtime: a log runtime axis (also with readable labels).
    """
    from matplotlib.figure import Figure

    steps = np.asarray(steps_deg, float)
    fig = Figure(figsize=(7.2, 4.6))
    ax = fig.subplots()
    for (label, ms), style in zip(runtime_ms, ("o-", "s--", "d-."), strict=False):
        ax.plot(steps, ms, style, color="tab:blue", label=label)
    ax.set_xscale("log")
    readable_log_axis(ax.xaxis)
    if log_runtime:
        ax.set_yscale("log")
        readable_log_axis(ax.yaxis)
    ax.set_xlabel("rotation quantization step [deg] (templates N = range / step)")
    ax.set_ylabel("runtime per pick [ms]", color="tab:blue")
    ax2 = ax.twinx()
    first_std = None
    for (label, deg), style in zip(angle_std_deg, ("^-", "v:", "x--"), strict=False):
        ax2.plot(steps, deg, style, color="tab:red", label=label)
        first_std = deg if first_std is None else first_std
    ax2.plot(steps, steps / math.sqrt(12), "-", color="0.6", lw=0.8, label="step / sqrt(12)")
    ax2.set_ylabel("angle error std [deg]", color="tab:red")
    if gross_rate is not None and first_std is not None:
        for s, g, v in zip(steps, gross_rate, first_std, strict=True):
            if g > 0:
                ax2.annotate(
                    f"{100 * g:.1f}% gross",
                    (s, v),
                    textcoords="offset points",
                    xytext=(4, -10),
                    fontsize=6,
                    color="tab:red",
                )
    for label, deg in marks:
        ax.axvline(deg, ls="--", color="gray")
        ax.text(
            deg,
            1.0,
            f" {label}: {deg:.2f} deg",
            rotation=90,
            va="top",
            fontsize=7,
            transform=ax.get_xaxis_transform(),
        )
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper center")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig
