"""Figures of simulated runs (matplotlib, Agg backend: no display needed).

* :func:`run_figure`: one run, like the paper's Figure 8 (trajectory percentage and deviation from
  the nominal path over time), with the top view of the path, the lane and the true trajectory.
* :func:`figure8`: several runs side by side, the paper's Figure 8 layout (one column per run).
* :func:`compare_figure`: the A/B comparisons, paired differences with their intervals (a forest plot).
"""

from __future__ import annotations

import math
from pathlib import Path as FsPath
from typing import Any
from collections.abc import Mapping, Sequence

__all__ = ["run_figure", "figure8", "lane_outline", "compare_figure"]


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def lane_outline(path_xy: Sequence[tuple[float, float]], d: float, n_arc: int = 24) -> list[list[tuple[float, float]]]:
    """Outlines of the capsules (segment + half-width ``d``) whose union is the lane, for drawing."""
    out = []
    for (x0, y0), (x1, y1) in zip(path_xy[:-1], path_xy[1:]):
        a = math.atan2(y1 - y0, x1 - x0)
        pts = []
        for i in range(n_arc + 1):                       # half circle around the end point
            t = a - math.pi / 2 + math.pi * i / n_arc
            pts.append((x1 + d * math.cos(t), y1 + d * math.sin(t)))
        for i in range(n_arc + 1):                       # and around the start point
            t = a + math.pi / 2 + math.pi * i / n_arc
            pts.append((x0 + d * math.cos(t), y0 + d * math.sin(t)))
        pts.append(pts[0])
        out.append(pts)
    return out


def _plot_time_series(ax_p: Any, ax_d: Any, result: Any, title: str = "") -> None:
    t = [s[0] for s in result.samples]
    pct = [s[1] for s in result.samples]
    dev = [s[2] for s in result.samples]
    ax_p.plot(t, pct, color="tab:blue", lw=1.5)
    ax_p.set_ylabel("trajectory [%]")
    ax_p.set_ylim(-2, 102)
    ax_p.grid(alpha=0.3)
    if title:
        ax_p.set_title(title, fontsize=10)
    ax_d.plot(t, dev, color="tab:red", lw=1.2)
    d = result.lane_half_width_m
    ax_d.axhline(d, color="k", ls="--", lw=0.8, label=f"d = {d:g} m")
    ax_d.set_ylabel("deviation [m]")
    ax_d.set_xlabel("time [s]")
    ax_d.set_ylim(0, max(d * 1.15, max(dev, default=0.0) * 1.05))
    ax_d.grid(alpha=0.3)
    ax_d.legend(loc="upper right", fontsize=8)


def run_figure(result: Any, file: str | FsPath) -> FsPath:
    """``file`` (PNG): top view (path, lane, true trajectory), trajectory % and deviation over time."""
    plt = _pyplot()
    fig = plt.figure(figsize=(9, 8))
    gs = fig.add_gridspec(3, 1, height_ratios=(1.4, 1, 1))
    ax_xy = fig.add_subplot(gs[0])
    for pts in lane_outline(result.path_xy, result.lane_half_width_m):
        ax_xy.fill([p[0] for p in pts], [p[1] for p in pts], color="#d9efd5", lw=0)
    ax_xy.plot([p[0] for p in result.path_xy], [p[1] for p in result.path_xy], "k--", lw=0.8, label="path")
    ax_xy.plot([s[3] for s in result.samples], [s[4] for s in result.samples], color="tab:red", lw=1.2,
               label="platform (true)")
    ax_xy.plot(*result.path_xy[0], "go", ms=6)
    ax_xy.plot(*result.path_xy[-1], "ks", ms=6)
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.set_xlabel("x [m]")
    ax_xy.set_ylabel("y [m]")
    ax_xy.legend(loc="best", fontsize=8)
    ax_xy.grid(alpha=0.3)
    status = f"{result.time_s:.1f} s" if result.completed else f"not completed ({result.end_state})"
    ax_xy.set_title(f"{result.path_name} {result.route}, {result.operator}"
                    f"{' ' + result.subject if result.subject else ''}, d = {result.lane_half_width_m:g} m: "
                    f"{status}, max deviation {result.max_deviation_m:.3f} m", fontsize=10)
    _plot_time_series(fig.add_subplot(gs[1]), fig.add_subplot(gs[2]), result)
    fig.tight_layout()
    out = FsPath(file)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def figure8(results: Sequence[Any], file: str | FsPath, titles: Sequence[str] | None = None) -> FsPath:
    """The paper's Figure 8 layout: for each run a column with trajectory % and deviation over time."""
    plt = _pyplot()
    n = max(1, len(results))
    fig, axes = plt.subplots(2, n, figsize=(5.5 * n, 6), squeeze=False, sharex="col")
    for i, r in enumerate(results):
        title = titles[i] if titles else (f"{r.subject} {r.route}, d = {r.lane_half_width_m:g} m"
                                           + (f": {r.time_s:.1f} s" if r.completed else ""))
        _plot_time_series(axes[0][i], axes[1][i], r, title)
    fig.tight_layout()
    out = FsPath(file)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def compare_figure(stats: Mapping[str, Any], file: str | FsPath,
                   metrics: Sequence[str] = ("completed", "time_s", "mean_deviation_m", "max_deviation_m",
                                             "wall_contact_s", "peak_force_n")) -> FsPath:
    """The A/B results: per metric a panel with one row per comparison, the paired difference B − A and its
    95 % interval (``stats``: name -> :class:`~iiwa_comanip.sim.compare.ComparisonStats`)."""
    from iiwa_comanip.sim.compare import METRICS

    plt = _pyplot()
    by_name = {m.name: m for m in METRICS}
    names = list(stats)
    cols = 3
    rows = int(math.ceil(len(metrics) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 0.55 * len(names) * rows + 1.6 * rows),
                             squeeze=False)
    for k, metric in enumerate(metrics):
        ax = axes[k // cols][k % cols]
        m = by_name[metric]
        ys = list(range(len(names)))[::-1]
        for y, name in zip(ys, names):
            iv = stats[name].diff[metric]
            if not math.isfinite(iv.mean):
                ax.text(0.0, y, "n/a", ha="center", va="center", fontsize=8, color="0.4")
                continue
            side = iv.excludes_zero()
            color = "tab:blue" if side > 0 else ("tab:red" if side < 0 else "0.35")
            ax.errorbar([iv.mean], [y], xerr=[[iv.mean - iv.lo], [iv.hi - iv.mean]], fmt="o", color=color,
                        capsize=3, ms=4, lw=1.2)
        ax.axvline(0.0, color="k", lw=0.8, ls="--")
        ax.set_yticks(ys)
        ax.set_yticklabels(names if k % cols == 0 else [""] * len(names), fontsize=8)
        ax.set_title(f"{m.label}" + (f" [{m.unit}]" if m.unit else ""), fontsize=9)
        ax.grid(alpha=0.3, axis="x")
        ax.tick_params(axis="x", labelsize=8)
    for k in range(len(metrics), rows * cols):
        axes[k // cols][k % cols].axis("off")
    fig.suptitle("A/B: paired difference B − A (same subjects and seeds), 95 % bootstrap interval", fontsize=10)
    fig.tight_layout()
    out = FsPath(file)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
