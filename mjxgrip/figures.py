"""Every figure mjxgrip draws, on matplotlib's object API (`matplotlib.figure.Figure`: no
pyplot state, no backend switch), from host (NumPy / JSON-like) data only.

- `convergence_png`, `pareto_png`: the optimizer's plots (PNG bytes, `write_pngs` writes them).
- `fig1`: the vision error cloud on the alignment map at dx = 0 (`mjxgrip run`).
- `fig3`: the paper's Fig. 3, runtime and angle-error std against the rotation quantization,
  the one implementation behind `mjxgrip run`'s `fig3_quantization.png` (`run_fig3`) and
  `mjxgrip vision`'s `fig3.png`.
- `outcome_map`: `mjxgrip align`'s fraction aligned and outcome classes.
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

from mjxgrip.files import atomic_write

__all__ = [
    "Series",
    "convergence_png",
    "fig1",
    "fig3",
    "outcome_map",
    "pareto_png",
    "png_bytes",
    "run_fig3",
    "write_pngs",
]

# one curve of `fig3`: (y values, matplotlib format, colour, label)
Series = tuple[Sequence[float], str, str, str]


def png_bytes(fig: Figure, dpi: int = 110) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def write_pngs(plots: dict[Path, Callable[[], bytes]]) -> None:
    """Render each PNG and write it to its path (atomically)."""
    for path, render in plots.items():
        atomic_write(path, render())


def convergence_png(history, population: int) -> bytes:
    """CMA-ES convergence: best so far, generation best and median, and sigma per evaluation."""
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
    return png_bytes(fig)


def pareto_png(points: dict[str, np.ndarray]) -> bytes:
    """Vision runtime against compensation margin, with the Pareto front."""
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
    return png_bytes(fig)


def fig1(
    path: Path,
    axes: tuple[np.ndarray, np.ndarray],
    vis: np.ndarray,
    aligned: np.ndarray,
    title: str,
) -> dict[str, float]:
    """Fig. 1 style: the vision error cloud (as grasp perturbations) on the alignment map at
    dx = 0.

    Args:
      path: the PNG.
      axes: the grid's dy (m) and dtheta (rad) axes.
      vis: (num, 3) the vision-error perturbations.
      aligned: (ny * nt + num,) aligned flags of the plane's grasps, then of `vis`'s.
      title: the figure's title.

    Returns:
      {"compensation_rate_plotted": the aligned fraction of `vis`}.
    """
    ys, ts = axes
    g = len(ys) * len(ts)
    al = aligned[:g].reshape(len(ys), len(ts))  # the plane at dx = 0
    fig = Figure(figsize=(7, 5))
    ax = fig.add_subplot(1, 1, 1)
    dy = (ys[1] - ys[0]) * 1e3 / 2 if len(ys) > 1 else 0.5
    dt = math.degrees(ts[1] - ts[0]) / 2 if len(ts) > 1 else 0.5
    ax.imshow(
        al.astype(float),
        origin="lower",
        aspect="auto",
        cmap="Blues",
        vmin=0,
        vmax=1.4,
        extent=[
            math.degrees(ts[0]) - dt,
            math.degrees(ts[-1]) + dt,
            ys[0] * 1e3 - dy,
            ys[-1] * 1e3 + dy,
        ],
    )
    va = aligned[g:]
    ax.scatter(
        np.degrees(vis[:, 2]),
        vis[:, 1] * 1e3,
        s=6,
        c=np.where(va, "tab:red", "black"),
        alpha=0.6,
        label="vision errors as grasp perturbations (black: not aligned; C MuJoCo rollouts)",
    )
    ax.set_xlabel("dtheta [deg]")
    ax.set_ylabel("dy [mm]")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return {"compensation_rate_plotted": float(va.mean())}


def fig3(
    path: Path,
    x: Sequence[float],
    *,
    runtimes: Sequence[Series],
    angle_stds: Sequence[Series],
    xlabel: str,
    runtime_label: str,
    angle_label: str,
    title: str,
    xscale: str = "linear",
    runtime_scale: str = "linear",
    markers: Sequence[tuple[float, str]] = (),
    notes: Sequence[tuple[str, float, float]] = (),
    legend: bool = True,
    figsize: tuple[float, float] = (6.4, 4.2),
) -> None:
    """The paper's Fig. 3: runtime (left axis) and angle-error std (right axis) against the
    rotation quantization.

    Args:
      path: the PNG (120 dpi).
      x: the quantization axis (rotation steps, or template counts).
      runtimes: runtime curves (ms) on the left axis.
      angle_stds: angle-error std curves (deg) on the right axis.
      xlabel, runtime_label, angle_label, title: axis labels and title.
      xscale, runtime_scale: the x axis's and the runtime axis's scales.
      markers: `(x, label)` dashed vertical lines (designs).
      notes: `(text, x, y)` small notes on the angle axis.
      legend: one legend for both axes; without it the axis labels take their curve's colour.
      figsize: inches.
    """
    fig = Figure(figsize=figsize)
    ax = fig.add_subplot(1, 1, 1)
    for values, fmt, colour, label in runtimes:
        ax.plot(x, values, fmt, color=colour, label=label)
    ax.set_xscale(xscale)
    ax.set_yscale(runtime_scale)
    ax.set_xlabel(xlabel)
    ax2 = ax.twinx()
    for values, fmt, colour, label in angle_stds:
        ax2.plot(x, values, fmt, color=colour, label=label, **({"lw": 0.8} if fmt == "-" else {}))
    if legend:
        ax.set_ylabel(runtime_label)
        ax2.set_ylabel(angle_label)
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper center")
    else:
        ax.set_ylabel(runtime_label, color=runtimes[0][2])
        ax2.set_ylabel(angle_label, color=angle_stds[0][2])
    for text, nx, ny in notes:
        ax2.annotate(
            text,
            (nx, ny),
            textcoords="offset points",
            xytext=(4, -10),
            fontsize=6,
            color="tab:red",
        )
    for mx, label in markers:
        ax.axvline(mx, ls="--", color="gray")
        ax.text(mx, ax.get_ylim()[1], f" {label}", rotation=90, va="top", fontsize=7)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def run_fig3(
    path: Path, rows: list[dict], runtime_label: str, markers: Sequence[tuple[float, str]]
) -> None:
    """`mjxgrip run`'s Fig. 3 (`fig3_quantization.png`) from its rows (theta_step_deg,
    num_templates, angle_std_deg, runtime_ms), with the designs `(template count, label)`."""
    fig3(
        path,
        [r["num_templates"] for r in rows],
        runtimes=[
            ([r["runtime_ms"] for r in rows], "o-", "tab:blue", f"runtime ({runtime_label})")
        ],
        angle_stds=[([r["angle_std_deg"] for r in rows], "s-", "tab:red", "angle error std")],
        xlabel="templates N (rotation range / step)",
        runtime_label="runtime per pick [ms]",
        angle_label="angle error std [deg]",
        title="vision: runtime and angle error against the rotation quantization",
        xscale="log",
        markers=markers,
        legend=False,
        figsize=(7, 4.5),
    )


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
    """`mjxgrip align`'s outcome map: the fraction aligned over dx x dtheta with the capability
    box, and the outcome classes at dx = 0.

    Args:
      path: the PNG.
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
    fig.colorbar(im, ax=axs[0])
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
    fig.savefig(path, dpi=120)
