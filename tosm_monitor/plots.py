"""
Matplotlib figures written to PNG files: the replay tool's per-bag plot.

Uses matplotlib's object-oriented API (``Figure``, no pyplot state, no GUI backend), and is
imported lazily, so matplotlib is needed only when a figure is drawn.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Sequence

from matplotlib.figure import Figure
import numpy as np
from tosm_monitor.monitor import MonitorOutput
from tosm_monitor.stability import StabilityEvaluator

__all__ = ['plot_replay']

_LEVEL_COLOURS = {'WARN': '#f5c400', 'CRITICAL': '#e03030'}


def plot_replay(path: Path, outputs: Sequence[MonitorOutput], report: Dict[str, Any],
                evaluator: StabilityEvaluator) -> None:
    """
    Draw φ over time with threshold bands and alarm episodes, φ_i, and the critical axis.

    Parameters
    ----------
    path
        PNG file to write.
    outputs
        The evaluated states, in time order.
    report
        The bag's summary (episodes, minimum, thresholds come from the monitor settings).
    evaluator
        The core (for the axis endpoints in the legend).

    """
    t0 = outputs[0].stamp
    t = np.array([o.stamp for o in outputs]) - t0
    margin = np.array([float(o.result.margin) for o in outputs])
    margins = np.array([o.result.margins for o in outputs])
    axis = np.array([int(o.result.critical_axis) + 1 for o in outputs])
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
