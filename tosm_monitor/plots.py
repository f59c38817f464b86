"""
Matplotlib figures written to PNG files: the replay tool's per-bag plot.

Uses matplotlib's object-oriented API (``Figure``, no pyplot state, no GUI backend), and is
imported lazily, so matplotlib is needed only when a figure is drawn.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Dict

from matplotlib.figure import Figure
import numpy as np
from tosm_monitor.monitor import ScoredSeries
from tosm_monitor.stability import StabilityEvaluator

__all__ = ['plot_replay']

_LEVEL_COLOURS = {'WARN': '#f5c400', 'CRITICAL': '#e03030'}


def plot_replay(path: Path, series: ScoredSeries, report: Dict[str, Any],
                evaluator: StabilityEvaluator) -> None:
    """
    Draw φ over time with threshold bands and alarm episodes, φ_i, and the critical axis.

    Parameters
    ----------
    path
        PNG file to write.
    series
        The evaluated states, in time order.
    report
        The bag's summary (episodes, minimum, thresholds come from the monitor settings).
    evaluator
        The core (for the axis endpoints in the legend).

    """
    t0 = float(series.stamp[0])
    t = series.stamp - t0
    margin = series.result.margin
    margins = series.result.margins
    axis = series.result.critical_axis + 1
    warn, critical = report.get('warn_threshold'), report.get('critical_threshold')
    fig = Figure(figsize=(11, 8))
    ax_phi, ax_axes, ax_crit = fig.subplots(3, 1, sharex=True,
                                            gridspec_kw={'height_ratios': [3, 2, 1]})
    low = min(float(margin.min()), critical if critical is not None else 0.0) - 0.1
    high = max(float(margins.max()), 1.0) + 0.1
    if warn is not None and critical is not None:
        ax_phi.axhspan(low, critical, color=_LEVEL_COLOURS['CRITICAL'], alpha=0.12, lw=0)
        ax_phi.axhspan(critical, warn, color=_LEVEL_COLOURS['WARN'], alpha=0.12, lw=0)
        ax_phi.axhline(warn, color=_LEVEL_COLOURS['WARN'], lw=1, ls='--',
                       label=f'warn {warn:g}')
        ax_phi.axhline(critical, color=_LEVEL_COLOURS['CRITICAL'], lw=1, ls='--',
                       label=f'critical {critical:g}')
    for episode in report.get('episodes', []):
        for ax in (ax_phi, ax_axes, ax_crit):
            ax.axvspan(episode['start'] - t0, episode['end'] - t0,
                       color=_LEVEL_COLOURS[episode['level']], alpha=0.25, lw=0)
    ax_phi.axhline(0.0, color='black', lw=0.8)
    ax_phi.plot(t, margin, color='black', lw=1.4, label='φ = min φ_i')
    k = int(np.argmin(margin))
    ax_phi.plot([t[k]], [margin[k]], 'v', color='#e03030', ms=9,
                label=f'min φ = {margin[k]:+.3f} at {t[k]:.2f} s, axis {axis[k]}')
    ax_phi.set_ylim(low, high)
    ax_phi.set_ylabel('TOSM φ [-]')
    ax_phi.legend(loc='lower left', fontsize=8, ncol=2)
    ax_phi.set_title(f"{Path(report['bag']).name} — {report['robot']}: "
                     f"{report.get('max_level', '?')}, {report.get('time_in_warn', 0):.2f} s "
                     f"WARN, {report.get('time_in_critical', 0):.2f} s CRITICAL")
    polygon = evaluator.polygon
    for i in range(polygon.n_axes):
        start, end = polygon.edge(i)
        ax_axes.plot(t, margins[:, i], lw=1,
                     label=f'φ_{i + 1} ({start[0]:+.2f},{start[1]:+.2f})→'
                           f'({end[0]:+.2f},{end[1]:+.2f})')
    ax_axes.axhline(0.0, color='black', lw=0.8)
    ax_axes.set_ylabel('per-axis φ_i [-]')
    ax_axes.legend(loc='upper right', fontsize=7, ncol=min(polygon.n_axes, 3))
    ax_crit.step(t, axis, where='post', color='#7a2ea0')
    ax_crit.set_yticks(range(1, polygon.n_axes + 1))
    ax_crit.set_ylabel('critical axis')
    ax_crit.set_xlabel(f'time [s] from {t0:.3f} s')
    for ax in (ax_phi, ax_axes, ax_crit):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _scatter(ax, points: np.ndarray, psi: np.ndarray, norm, size: float = 6.0):
    return ax.scatter(points[:, 0], points[:, 1], points[:, 2], c=psi, cmap='viridis',
                      norm=norm, s=size, depthshade=False, linewidths=0)


def plot_workspace(path: Path, workspace_map: Any, robot: str, arm: str) -> None:
    """
    Draw ψ over the workspace like the paper's Figs. 6, 8 and 10.

    (a) axonometric view of every reachable point coloured by ψ; (b) a section: the half
    y <= 0; (c) the X-Y plane (the equator of every sphere, elevation 0); (d) the X-Z plane
    (azimuth 0 and π).
    """
    from matplotlib.colors import Normalize

    grid, psi = workspace_map.grid, workspace_map.psi
    ok = np.isfinite(psi)
    points = grid.points[ok]
    values = psi[ok]
    fig = Figure(figsize=(12, 10))
    if not ok.any():
        ax = fig.add_subplot(1, 1, 1)
        ax.text(0.5, 0.5, 'no reachable point', ha='center', va='center')
        fig.savefig(path, dpi=90)
        return
    norm = Normalize(vmin=float(values.min()), vmax=float(values.max()))
    ax = fig.add_subplot(2, 2, 1, projection='3d')
    artist = _scatter(ax, points, values, norm, 3.0)
    ax.set_title('(a) axonometric view')
    half = points[:, 1] <= 1e-9
    ax = fig.add_subplot(2, 2, 2, projection='3d')
    _scatter(ax, points[half], values[half], norm, 4.0)
    ax.set_title('(b) section: y ≤ 0')
    index = grid.index[ok]
    # The ring at elevation 0 (j = (N_b + 1) / 2), or the two closest when N_b is even.
    rings = [(grid.n_b + 1) // 2] if grid.n_b % 2 else [grid.n_b // 2, grid.n_b // 2 + 1]
    equator = np.isin(index[:, 2], rings)
    # The azimuth rings nearest 0 and π (the grid has no exact θ = 0 when N_a is odd).
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    plane = np.abs(np.sin(azimuth)) <= math.sin(math.pi / grid.n_a) + 1e-9
    for position, rows, (u, v), title in (
            (3, equator, (0, 1), '(c) X-Y plane (elevation 0)'),
            (4, plane, (0, 2), '(d) X-Z plane (azimuth nearest 0 and π)')):
        ax = fig.add_subplot(2, 2, position)
        ax.scatter(points[rows, u], points[rows, v], c=values[rows], cmap='viridis',
                   norm=norm, s=12)
        ax.set_title(title)
        ax.set_xlabel(f"{'xyz'[u]} [m]")
        ax.set_ylabel(f"{'xyz'[v]} [m]")
        ax.set_aspect('equal')
    for k in (0, 1):
        axis3d = fig.axes[k]
        axis3d.set_xlabel('x [m]')
        axis3d.set_ylabel('y [m]')
        axis3d.set_zlabel('z [m]')
    stats = workspace_map.statistics()
    fig.suptitle(f'{robot}, {arm} arm, {workspace_map.case} case: ψ max {stats["max"]:.2f}, '
                 f'min {stats["min"]:.2f}, mean {stats["mean"]:.2f}\n{stats["points"]} '
                 f'reachable points, {workspace_map.method}; arm base frame [m]')
    fig.subplots_adjust(left=0.06, right=0.88, top=0.90, bottom=0.06, wspace=0.25,
                        hspace=0.25)
    fig.colorbar(artist, cax=fig.add_axes([0.91, 0.2, 0.02, 0.6]), label='ψ [-]')
    fig.savefig(path, dpi=90)


def plot_sweeps(path: Path, values: np.ndarray, curves: Dict[int, np.ndarray],
                kind: str) -> None:
    """Draw φ against the speed or acceleration of joints 1-3 (paper Figs. 7 and 9)."""
    fig = Figure(figsize=(7, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    for number, margin in curves.items():
        ax.plot(values, margin, lw=1.6, label=f'configuration {number}')
    unit = 'rad/s' if kind == 'speed' else 'rad/s²'
    ax.set_xlabel(f'joint {kind} of joints 1-3 [{unit}]')
    ax.set_ylabel('TOSM φ [-]')
    ax.set_title(f'φ against joint {kind} (Table 2 configurations)')
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
