"""Every report figure: its axes, labels, legends and limits (read back from the Figure)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg

from mjxgrip import config, figures, grasp


def _tick_labels(fig, axis):
    """The tick labels drawn (inside the axis' view) and their boxes on the canvas."""
    FigureCanvasAgg(fig).draw()
    renderer = fig.canvas.get_renderer()
    lo, hi = sorted(axis.get_view_interval())
    out = []
    for which in ("major", "minor"):
        ticks = axis.get_major_ticks() if which == "major" else axis.get_minor_ticks()
        locs = axis.get_majorticklocs() if which == "major" else axis.get_minorticklocs()
        for tick, loc in zip(ticks, locs, strict=False):
            label = tick.label1
            if lo <= loc <= hi and label.get_visible() and label.get_text():
                out.append((label.get_text(), label.get_window_extent(renderer)))
    return out


def _no_overlap(labels) -> bool:
    boxes = [b for _, b in labels]
    return not any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1 :])


def test_fig1_has_a_colour_legend_grid_limits_and_counts_points_outside():
    ys = np.linspace(-0.002, 0.002, 5)
    ts = np.radians(np.linspace(-8.0, 8.0, 5))
    plane = np.zeros((5, 5), bool)
    plane[1:4, 1:4] = True
    vis = np.array(
        [[0, 0.0, 0.0], [0, 0.001, 0.05], [0, 0.004, 0.0], [0, 0.0, math.radians(-20.0)]]
    )
    fig, info = figures.fig1_figure(ys, ts, plane, vis, np.array([1, 0, 0, 1], bool), "t")
    assert info == {"compensation_rate_plotted": 0.5, "num_points": 4, "num_outside_grid": 2}
    ax, bar = fig.axes
    assert ax.get_xlabel() == "perturbation dtheta [deg]"
    assert ax.get_ylabel() == "perturbation dy (lateral) [mm]"
    assert bar.get_ylabel() == "grid grasp at dx = 0 (C MuJoCo rollout)"
    assert [t.get_text() for t in bar.get_yticklabels()] == ["not aligned", "aligned"]
    # limits: the grid's cells (half a step beyond the outer grasps), not the points
    assert ax.get_xlim() == pytest.approx((-10.0, 10.0))
    assert ax.get_ylim() == pytest.approx((-2.5, 2.5))
    assert "2 outside the grid" in ax.get_title()
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "outside the grid: 2 of 4, drawn on its edge" in legend
    assert "vision-error grasp, aligned (2)" in legend
    # the outside points are drawn on the edges they crossed
    edge = np.asarray(ax.collections[-1].get_offsets())
    assert sorted(map(tuple, edge.round(6))) == [(-10.0, 0.0), (0.0, 2.5)]


def test_fig1_with_every_point_inside_says_so():
    ys, ts = np.linspace(-0.002, 0.002, 3), np.radians(np.linspace(-8.0, 8.0, 3))
    fig, info = figures.fig1_figure(
        ys, ts, np.ones((3, 3), bool), np.zeros((3, 3)), np.ones(3, bool), "t"
    )
    assert info["num_outside_grid"] == 0 and "0 outside the grid" in fig.axes[0].get_title()
    assert not any("outside" in t.get_text() for t in fig.axes[0].get_legend().get_texts())


@pytest.mark.parametrize("log_runtime", [False, True])
def test_fig3_labels_and_readable_log_ticks(log_runtime):
    steps = np.geomspace(0.5, 20.0, 12)
    fig = figures.fig3_figure(
        steps,
        [("runtime (model)", 2.0 + 40.0 / steps)],
        [("angle error std", steps / 3.5)],
        title="vision: runtime and angle error",
        marks=[("initial", 5.0), ("optimized", 2.5)],
        gross_rate=np.where(steps > 15, 0.1, 0.0),
        log_runtime=log_runtime,
    )
    ax, ax2 = fig.axes
    assert ax.get_xscale() == "log"
    assert ax.get_xlabel().startswith("rotation quantization step [deg]")
    assert ax.get_ylabel() == "runtime per pick [ms]"
    assert ax2.get_ylabel() == "angle error std [deg]"
    assert ax.get_title() == "vision: runtime and angle error"
    texts = [t.get_text() for t in ax.texts]
    assert " initial: 5.00 deg" in texts and " optimized: 2.50 deg" in texts
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == ["runtime (model)", "angle error std", "step / sqrt(12)"]
    for axis in [ax.xaxis] + ([ax.yaxis] if log_runtime else []):
        labels = _tick_labels(fig, axis)
        assert 3 <= len(labels) <= 10, labels
        assert _no_overlap(labels), [t for t, _ in labels]
        assert all("times" not in t and "^" not in t for t, _ in labels)  # plain numbers
    assert [t for t, _ in _tick_labels(fig, ax.xaxis)] == ["0.5", "1", "2", "5", "10", "20"]


def test_the_default_log_ticks_would_overlap():
    """The check above can fail: matplotlib's own labels on this axis overlap."""
    from matplotlib.figure import Figure

    def labels(readable: bool):
        fig = Figure(figsize=(4.0, 4.6))
        ax = fig.subplots()
        ax.plot(np.geomspace(30, 700, 12), np.ones(12))
        ax.set_xscale("log")
        if readable:
            figures.readable_log_axis(ax.xaxis)
        return _tick_labels(fig, ax.xaxis)

    assert not _no_overlap(labels(False))
    assert _no_overlap(labels(True)) and [t for t, _ in labels(True)] == ["50", "100", "200", "500"]


def test_outcome_map_labels():
    task = config.load_task("smoke")
    perts, shape = grasp.grid_perturbations(task.perturb)
    aligned = np.abs(perts[:, 2]) < 0.05
    status = np.full(len(perts), int(grasp.Status.SUCCESS))
    axes = grasp.grid_axes(task.perturb)
    box = (0.002, 0.002, 0.0)
    fig = figures.outcome_map_figure(aligned, status, shape, axes, box, grasp.Status, "map")
    a, b, bar = fig.axes
    assert a.get_xlabel() == b.get_xlabel() == "perturbation dtheta [deg]"
    assert a.get_ylabel() == "perturbation dx (closing axis) [mm]"
    assert b.get_ylabel() == "perturbation dy (lateral) [mm]"
    assert a.get_title() == "fraction aligned (over dy)" and b.get_title() == "outcome at dx = 0"
    assert bar.get_ylabel() == "fraction aligned"
    assert fig._suptitle.get_text() == "map"
    assert "aligned" in [t.get_text() for t in b.get_legend().get_texts()]


def test_convergence_and_pareto_labels():
    history = [
        SimpleNamespace(
            generation=g, best_fitness=1.0 / (g + 1), fitness=np.array([1.0, 2.0]), sigma=0.3
        )
        for g in range(3)
    ]
    fig = figures.convergence_figure(history, 2)
    ax, ax2 = fig.axes
    assert ax.get_xlabel() == "objective evaluations"
    assert ax.get_ylabel() == "objective (lower is better)"
    assert ax2.get_ylabel() == "sigma (normalized units)" and ax.get_title() == "CMA-ES convergence"
    np.testing.assert_array_equal(ax.lines[0].get_xdata(), [2, 4, 6])
    points = {
        "runtime_s": np.array([0.01, 0.02, 0.03]),
        "margin": np.array([-0.1, 0.0, 0.1]),
        "valid": np.array([True, True, False]),
        "front": np.array([0, 1]),
    }
    fig = figures.pareto_figure(points)
    (ax,) = fig.axes
    assert ax.get_xlabel() == "vision runtime per pick (s)"
    assert ax.get_ylabel() == "compensation margin (rate - target)"
    assert ax.get_title() == "Vision runtime vs compensation margin"
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == ["evaluated designs", "not manufacturable", "Pareto front"]


def test_vision_report_fig3_is_the_one_implementation(tmp_path, monkeypatch):
    from mjxgrip import vision

    report = vision.report
    made = []
    fig3 = figures.fig3_figure

    def recorded(*a, **k):
        made.append(fig3(*a, **k))
        return made[-1]

    monkeypatch.setattr(figures, "fig3_figure", recorded)
    rows = [
        {"step_deg": s, "std_theta_deg": s / 4, "std_theta_template_deg": s / 3, "gross_rate": g}
        for s, g in ((1.0, 0.0), (2.0, 0.0), (5.0, 0.05))
    ]
    runtime = {"jax_s": [0.02, 0.01, 0.005], "device": "cpu", "method": "ncc"}
    report._fig3(tmp_path / "fig3.png", rows, runtime)
    assert (tmp_path / "fig3.png").stat().st_size > 0
    (fig,) = made
    ax, ax2 = fig.axes
    assert ax.get_yscale() == "log" and ax.get_xscale() == "log"
    assert ax.get_title() == "ncc matcher: runtime and angle error vs quantization"
    assert [t.get_text() for t in ax.get_legend().get_texts()][:1] == ["runtime JAX (cpu)"]
    assert "5.0% gross" in [t.get_text() for t in ax2.texts]
