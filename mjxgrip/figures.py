"""Every figure mjxgrip draws, on matplotlib's object API (`matplotlib.figure.Figure`: no
pyplot state, no backend switch, safe in the report threads), from host (NumPy / JSON-like) data
only, one implementation each.

Each `*_figure` function builds and returns a Figure, so tests read back its axes, labels and
legend; the thin writers beside them save it. Perturbations are [dx_m, dy_m, dtheta_rad]; the
figures show mm and degrees.

- `convergence_figure`, `pareto_figure`: the optimizer's plots (`convergence_png`,
  `pareto_png`: their PNG bytes, `write_pngs` writes them).
- `fig1_figure`: the vision error cloud on the alignment map at dx = 0 (`mjxgrip run`'s
  `fig1_overlay.png`, `fig1`), with a colour legend and the points outside the grid counted.
- `fig3_figure`: the paper's Fig. 3, runtime and angle-error std against the rotation
  quantization (readable log ticks, `readable_log_axis`), the one implementation behind
  `mjxgrip run`'s `fig3_quantization.png` (`run_fig3`) and `mjxgrip vision`'s `fig3.png`.
- `outcome_map_figure`: `mjxgrip align`'s fraction aligned and outcome classes
  (`outcome_map` writes it).
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

from mjxgrip.files import atomic_write

__all__ = [
    "convergence_figure",
    "convergence_png",
    "fig1",
    "fig1_figure",
    "fig3_figure",
    "outcome_map",
    "outcome_map_figure",
    "pareto_figure",
    "pareto_png",
    "png_bytes",
    "readable_log_axis",
    "run_fig3",
    "write_pngs",
]


def png_bytes(fig: Figure, dpi: int = 110) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def write_pngs(plots: dict[Path, Callable[[], bytes]]) -> None:
    """Render each PNG and write it to its path (atomically)."""
    for path, render in plots.items():
        atomic_write(path, render())


def convergence_figure(history, population: int) -> Figure:
    """The CMA-ES convergence plot: best so far, generation best and median against the
    objective evaluations, and sigma on a second axis."""
    evals = np.array([(int(r.generation) + 1) * population for r in history])
    best = np.array([float(r.best_fitness) for r in history])
    fit = [np.where(np.isfinite(r.fitness), r.fitness, np.nan) for r in history]
    gen_best = np.array([np.nanmin(f) if np.any(np.isfinite(f)) else np.nan for f in fit])
    gen_median = np.array([np.nanmedian(f) if np.any(np.isfinite(f)) else np.nan for f in fit])
    sigma = np.array([float(r.sigma) for r in history])
    fig = Figure(figsize=(7.0, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(evals, best, "k-", lw=2, label="best so far")
    ax.plot(evals, gen_best, "C0.-", lw=1, label="generation best")
    ax.plot(evals, gen_median, "C1.-", lw=1, label="generation median")
    finite = np.concatenate([best, gen_best, gen_median])
    finite = finite[np.isfinite(finite)]
    if finite.size and finite.min() > 0:
        ax.set_yscale("log")
    elif finite.size:
        ax.set_yscale("symlog", linthresh=max(1e-3, float(np.abs(finite).min()) or 1e-3))
    ax.set_xlabel("objective evaluations")
    ax.set_ylabel("objective (lower is better)")
    ax.grid(True, alpha=0.3)
    ax2 = ax.twinx()
    ax2.semilogy(evals, sigma, "C2--", lw=1, label="CMA-ES sigma")
    ax2.set_ylabel("sigma (normalized units)")
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], loc="upper right", fontsize=8)
    ax.set_title("CMA-ES convergence")
    fig.tight_layout()
    return fig


def convergence_png(history, population: int) -> bytes:
    """`convergence_figure` as PNG bytes."""
    return png_bytes(convergence_figure(history, population))


def pareto_figure(points: dict[str, np.ndarray]) -> Figure:
    """Vision runtime against the compensation margin of every evaluated design, with the
    Pareto front (`points` from `optimize.pareto_front`)."""
    fig = Figure(figsize=(6.0, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    rt, mg, valid, front = points["runtime_s"], points["margin"], points["valid"], points["front"]
    ax.scatter(rt[valid], mg[valid], s=8, c="0.6", label="evaluated designs")
    if np.any(~valid):
        ax.scatter(rt[~valid], mg[~valid], s=8, c="C3", marker="x", label="not manufacturable")
    if front.size:
        ax.plot(rt[front], mg[front], "C0o-", ms=5, label="Pareto front")
    ax.axhline(0.0, color="k", lw=0.8, ls=":")
    ax.set_xlabel("vision runtime per pick (s)")
    ax.set_ylabel("compensation margin (rate - target)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Vision runtime vs compensation margin")
    fig.tight_layout()
    return fig


def pareto_png(points: dict[str, np.ndarray]) -> bytes:
    """`pareto_figure` as PNG bytes."""
    return png_bytes(pareto_figure(points))


def readable_log_axis(axis: Any) -> None:
    """Plain tick labels at 1, 2 and 5 per decade on a log axis, no minor labels: the default
    labels every minor tick of a short range in scientific notation, and they overlap."""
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
) -> tuple[Figure, dict[str, Any]]:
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


def fig1(
    path: Path,
    axes: tuple[np.ndarray, np.ndarray],
    vis: np.ndarray,
    aligned: np.ndarray,
    title: str,
) -> dict[str, Any]:
    """`mjxgrip run`'s Fig. 1 (`fig1_figure`) written to `path` (120 dpi).

    Args:
      path: the PNG.
      axes: the grid's dy (m) and dtheta (rad) axes.
      vis: (num, 3) the vision-error perturbations.
      aligned: (ny * nt + num,) aligned flags of the plane's grasps, then of `vis`'s.
      title: the figure's title.

    Returns:
      `fig1_figure`'s {"compensation_rate_plotted", "num_points", "num_outside_grid"}.
    """
    ys, ts = axes
    g = len(ys) * len(ts)
    aligned = np.asarray(aligned)
    plane = aligned[:g].reshape(len(ys), len(ts))  # the plane at dx = 0
    fig, info = fig1_figure(ys, ts, plane, vis, aligned[g:], title)
    fig.savefig(path, dpi=120)
    return info


def fig3_figure(
    steps_deg: Sequence[float],
    runtime_ms: Sequence[tuple[str, Sequence[float]]],
    angle_std_deg: Sequence[tuple[str, Sequence[float]]],
    *,
    title: str,
    marks: Sequence[tuple[str, float]] = (),
    gross_rate: Sequence[float] | None = None,
    log_runtime: bool = False,
) -> Figure:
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


def run_fig3(
    path: Path, rows: list[dict], runtime_label: str, marks: Sequence[tuple[str, float]]
) -> None:
    """`mjxgrip run`'s Fig. 3 (`fig3_quantization.png`, `fig3_figure`) from its rows
    (theta_step_deg, angle_std_deg, gross_rate, runtime_ms), with the designs
    `(label, step in degrees)` marked."""
    fig = fig3_figure(
        [r["theta_step_deg"] for r in rows],
        [(f"runtime ({runtime_label})", [r["runtime_ms"] for r in rows])],
        [("angle error std", [r["angle_std_deg"] for r in rows])],
        title="vision: runtime and angle error against the rotation quantization",
        marks=marks,
        gross_rate=[r["gross_rate"] for r in rows],
    )
    fig.savefig(path, dpi=120)


def outcome_map_figure(
    aligned: np.ndarray,
    status: np.ndarray,
    grid_shape: tuple[int, int, int],
    axes: tuple[np.ndarray, np.ndarray, np.ndarray],
    box: Any,
    statuses: Any,
    title: str,
) -> Figure:
    """`mjxgrip align`'s outcome map: the fraction aligned over dx x dtheta with the capability
    box, and the outcome classes at dx = 0.

    Args:
      aligned, status: (G,) aligned flags and statuses of the grid's grasps.
      grid_shape: (nx, ny, nt).
      axes: the grid's dx (m), dy (m) and dtheta (rad) axes.
      box: the capability box's half-widths [dx_m, dy_m, dtheta_rad].
      statuses: the status enum (`grasp.Status`), in its order.
      title: the figure's title.
    """
    xs, ys, ts = axes
    a = np.asarray(aligned, float).reshape(grid_shape)
    st = np.asarray(status).reshape(grid_shape)
    frac = a.mean(axis=1)  # over y: (nx, nt)
    fail = (st == statuses.SIM_FAILURE).mean(axis=1)
    fig = Figure(figsize=(11, 4.2))
    axs = fig.subplots(1, 2)
    ext = [math.degrees(ts[0]), math.degrees(ts[-1]), xs[0] * 1e3, xs[-1] * 1e3]
    dt = math.degrees(ts[1] - ts[0]) / 2 if len(ts) > 1 else 0.5
    dx = (xs[1] - xs[0]) * 1e3 / 2 if len(xs) > 1 else 0.5
    ext = [ext[0] - dt, ext[1] + dt, ext[2] - dx, ext[3] + dx]
    im = axs[0].imshow(
        frac, origin="lower", aspect="auto", extent=ext, vmin=0, vmax=1, cmap="viridis"
    )
    hx, hy, ht = (float(v) for v in box)
    axs[0].add_patch(
        Rectangle(
            (-math.degrees(ht), -hx * 1e3),
            2 * math.degrees(ht),
            2 * hx * 1e3,
            fill=False,
            ec="red",
            lw=2,
            label=f"capability box (+-{hy * 1e3:.1f} mm in y)",
        )
    )
    axs[0].set_xlabel("perturbation dtheta [deg]")
    axs[0].set_ylabel("perturbation dx (closing axis) [mm]")
    axs[0].set_title("fraction aligned (over dy)")
    axs[0].legend(loc="upper right", fontsize=8)
    fig.colorbar(im, ax=axs[0], label="fraction aligned")
    mid = grid_shape[0] // 2
    cls = st[mid]  # (ny, nt) at dx = 0
    # one colour per status, in its order (SUCCESS: success but misaligned)
    colour = {
        statuses.SUCCESS: "#2a9d8f",
        statuses.SLIPPED: "#e9c46a",
        statuses.DROPPED: "#f4a261",
        statuses.MISSED: "#e76f51",
        statuses.SIM_FAILURE: "#6d597a",
        statuses.NOT_LIFTED: "#b5838d",
        statuses.UNSETTLED: "#9c6644",
        statuses.APPROACH_COLLISION: "#adb5bd",
    }
    cmap = ListedColormap([colour[s] for s in statuses])
    ext2 = [ext[0], ext[1], ys[0] * 1e3 - 0.5, ys[-1] * 1e3 + 0.5]
    shown = np.where(np.asarray(aligned).reshape(grid_shape)[mid], -1, cls)
    cmap2 = ListedColormap(["#1d3557"] + list(cmap.colors))
    axs[1].imshow(
        shown + 1,
        origin="lower",
        aspect="auto",
        extent=ext2,
        vmin=-0.5,
        vmax=len(cmap2.colors) - 0.5,
        cmap=cmap2,
        interpolation="nearest",
    )
    axs[1].set_xlabel("perturbation dtheta [deg]")
    axs[1].set_ylabel("perturbation dy (lateral) [mm]")
    names = ["aligned", "success, misaligned"] + [
        s.name.lower().replace("_", " ") for s in list(statuses)[1:]
    ]
    handles = [Rectangle((0, 0), 1, 1, color=c) for c in cmap2.colors]
    axs[1].legend(handles, names, fontsize=7, loc="upper right")
    axs[1].set_title("outcome at dx = 0")
    fig.suptitle(title + (f"   (sim failures {fail.mean():.1%})" if fail.any() else ""))
    fig.tight_layout()
    return fig


def outcome_map(
    path: Path,
    aligned: np.ndarray,
    status: np.ndarray,
    grid_shape: tuple[int, int, int],
    axes: tuple[np.ndarray, np.ndarray, np.ndarray],
    box: Any,
    statuses: Any,
    title: str,
) -> None:
    """`outcome_map_figure` written to `path` (120 dpi)."""
    fig = outcome_map_figure(aligned, status, grid_shape, axes, box, statuses, title)
    fig.savefig(path, dpi=120)
