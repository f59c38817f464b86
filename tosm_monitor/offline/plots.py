"""
Matplotlib figures written to PNG files.

The replay tool's per-bag plot, the workspace maps and sweeps, and ``tosm_check --plot``'s
top view of the support polygon (``support_polygon_view`` computes what it draws).

Uses matplotlib's object-oriented API (``Figure``, no pyplot state, no GUI backend), and is
imported lazily, so matplotlib is needed only when a figure is drawn.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Tuple

from matplotlib.figure import Figure
import numpy as np
from tosm_monitor.core.acceleration_limits import AdmissibleSet
from tosm_monitor.core.robot import RobotModel
from tosm_monitor.core.stability import StabilityEvaluator, StabilityResult
from tosm_monitor.offline.series_digest import PlotData

__all__ = ['AxisView', 'DroppedContact', 'PolygonView', 'plot_replay', 'plot_support_polygon',
           'plot_sweeps', 'plot_workspace', 'support_polygon_view']

_LEVEL_COLOURS = {'WARN': '#f5c400', 'CRITICAL': '#e03030'}


def _broken(t: np.ndarray, values: np.ndarray, max_gap: float) -> Tuple[np.ndarray, np.ndarray]:
    """Return ``t``, ``values`` with a NaN row in each interval over ``max_gap`` (no line)."""
    cut = np.flatnonzero(np.diff(t) > max_gap) + 1
    if not len(cut):
        return t, values
    return (np.insert(t.astype(float), cut, np.nan),
            np.insert(values.astype(float), cut, np.nan, axis=0))


def plot_replay(path: Path, data: PlotData, report: Dict[str, Any],
                evaluator: StabilityEvaluator) -> None:
    """
    Draw φ over time with threshold bands and alarm levels, φ_i, and the critical axis.

    Each span is shaded in the alarm level it had (WARN, CRITICAL), the gaps without a margin
    (``report['coverage']``) in grey, and no line bridges an interval over ``max_gap``; a
    long series (``data.long``) is drawn as its envelope (the least φ of each bin as the
    line, the band to the largest shaded), and the title names an error (a damaged bag).

    Parameters
    ----------
    path
        PNG file to write.
    data
        The points to draw (``series_digest.SeriesDigest.plot_data``).
    report
        The bag's summary (start, coverage, minimum, thresholds, errors).
    evaluator
        The core (for the axis endpoints in the legend).

    """
    t0 = float(report.get('start', data.t[0]))
    t = data.t - t0
    warn, critical = report.get('warn_threshold'), report.get('critical_threshold')
    max_gap = float(((report.get('settings') or {}).get('estimator') or {}).get('max_gap', 0.1))
    fig = Figure(figsize=(11, 8))
    ax_phi, ax_axes, ax_crit = fig.subplots(3, 1, sharex=True,
                                            gridspec_kw={'height_ratios': [3, 2, 1]})
    low = min(data.minimum[1], critical if critical is not None else 0.0) - 0.1
    high = max(data.highest, 1.0) + 0.1
    if warn is not None and critical is not None:
        ax_phi.axhspan(low, critical, color=_LEVEL_COLOURS['CRITICAL'], alpha=0.12, lw=0)
        ax_phi.axhspan(critical, warn, color=_LEVEL_COLOURS['WARN'], alpha=0.12, lw=0)
        ax_phi.axhline(warn, color=_LEVEL_COLOURS['WARN'], lw=1, ls='--',
                       label=f'warn {warn:g}')
        ax_phi.axhline(critical, color=_LEVEL_COLOURS['CRITICAL'], lw=1, ls='--',
                       label=f'critical {critical:g}')
    panels = (ax_phi, ax_axes, ax_crit)
    pixel = (float(t[-1]) - float(t[0])) / _PIXELS if len(t) > 1 else 0.0
    for level in ('WARN', 'CRITICAL'):
        _shade(panels, [(a - t0, b - t0) for a, b, name in data.level_spans if name == level],
               pixel, facecolor=_LEVEL_COLOURS[level], alpha=0.25)
    gaps = (report.get('coverage') or {}).get('gaps', [])
    _shade(panels, [(gap['start'] - t0, gap['end'] - t0) for gap in gaps], pixel,
           facecolor='0.55', alpha=0.3, hatch='//', label='no margin')
    ax_phi.axhline(0.0, color='black', lw=0.8)
    long = data.long
    if long:
        bridge = max_gap + 3.0 * float(np.median(np.diff(t)))   # a bin is wider than max_gap
        band_t, band = _broken(t, np.column_stack([data.margin_low, data.margin_high]),
                               bridge)
        ax_phi.fill_between(band_t, band[:, 0], band[:, 1], color='0.5', alpha=0.35, lw=0,
                            label='φ, range per bin')
        lines_t, phi_line = _broken(t, data.margin_low, bridge)
        ax_phi.plot(lines_t, phi_line, color='black', lw=1.0, label='φ = min φ_i, least per bin')
        axes_t, axes_lines = _broken(t, data.margins_low, bridge)
    else:
        lines_t, phi_line = _broken(t, data.margin_low, max_gap)
        ax_phi.plot(lines_t, phi_line, color='black', lw=1.4, label='φ = min φ_i')
        axes_t, axes_lines = _broken(t, data.margins_low, max_gap)
    worst_t, worst_margin, worst_axis = data.minimum
    ax_phi.plot([worst_t - t0], [worst_margin], 'v', color='#e03030', ms=9,
                label=f'min φ = {worst_margin:+.3f} at {worst_t - t0:.2f} s, axis {worst_axis}')
    ax_phi.set_ylim(low, high)
    ax_phi.set_ylabel('TOSM φ [-]')
    ax_phi.legend(loc='lower left', fontsize=8, ncol=2)
    title = (f"{Path(report['bag']).name} — {report['robot']}: "
             f"{report.get('max_level', '?')}, {report.get('time_in_warn', 0):.2f} s "
             f"WARN, {report.get('time_in_critical', 0):.2f} s CRITICAL")
    errors = report.get('errors') or []
    if errors:
        text = ' '.join(errors[0].split()).replace(f"{report['bag']}: ", '', 1)
        title += f'\nERROR: {text[:110]}{"…" if len(text) > 110 else ""}'
    ax_phi.set_title(title, fontsize=10)
    polygon = evaluator.polygon
    for i in range(polygon.n_axes):
        start, end = polygon.edge(i)
        ax_axes.plot(axes_t, axes_lines[:, i], lw=1,
                     label=f'φ_{i + 1} ({start[0]:+.2f},{start[1]:+.2f})→'
                           f'({end[0]:+.2f},{end[1]:+.2f})')
    ax_axes.axhline(0.0, color='black', lw=0.8)
    ax_axes.set_ylabel('per-axis φ_i [-]' + (', least per bin' if long else ''))
    ax_axes.legend(loc='upper right', fontsize=7, ncol=min(polygon.n_axes, 3))
    if long:          # the axis of each bin's least φ, as dots: a step line would fill solid
        ax_crit.plot(data.worst_t - t0, data.worst_axis, '.', ms=2, color='#7a2ea0')
    else:
        crit_t, crit = _broken(t, data.worst_axis, max_gap)
        ax_crit.step(crit_t, crit, where='post', color='#7a2ea0')
    ax_crit.set_yticks(range(1, polygon.n_axes + 1))
    ax_crit.set_ylabel('critical axis')
    ax_crit.set_xlabel(f'time [s] from the first joint state, {t0:.3f} s')
    for ax in (ax_phi, ax_axes, ax_crit):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


_PIXELS = 1200               # the replay plot's width in pixels (11 in at 110 dpi)


def _shade(panels, spans: Sequence[Tuple[float, float]], pixel: float,
           label: Optional[str] = None, **style: Any) -> None:
    """
    Shade time spans over the full height of each panel, one collection per panel.

    Spans (start, end) [s], in time order, closer than ``pixel`` [s] are merged: an hour-long
    bag has thousands of alarm runs, each a patch per panel as ``axvspan``s (~24 MB an hour
    of bag, the replay's memory growing with the bag), most narrower than a pixel.
    """
    from matplotlib.collections import PolyCollection
    merged: list = []
    for start, end in spans:
        if merged and start - merged[-1][1] <= pixel:
            merged[-1][1] = max(merged[-1][1], end)
        else:
            merged.append([start, end])
    if not merged:
        return
    boxes = [[(a, 0.0), (a, 1.0), (b, 1.0), (b, 0.0)] for a, b in merged]
    for k, ax in enumerate(panels):
        ax.add_collection(PolyCollection(boxes, transform=ax.get_xaxis_transform(),
                                         linewidths=0, label=label if k == 0 else None,
                                         **style))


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


# -- tosm_check --plot: the support polygon seen from above ------------------------------------

_ON_EDGE_TOL = 1e-6    # [m] a dropped contact this close to an edge line lies on that edge


@dataclass(frozen=True)
class AxisView:
    """
    One tip-over axis as drawn.

    Attributes
    ----------
    number
        1-based axis number, as ``tosm_check`` prints it (axis i runs p_i -> p_{i+1}).
    start, end
        (3,) endpoints p_i, p_{i+1} in the base frame [m] (``polygon.edge(number - 1)``).
    start_contact, end_contact
        0-based index of each endpoint among the config's contacts.
    label_position
        (2,) base-frame (x, y) of the axis label, outside the polygon [m].
    tom, margin
        TOM_i [N·m] and φ_i [-] at rest in the drawn posture.

    """

    number: int
    start: np.ndarray
    end: np.ndarray
    start_contact: int
    end_contact: int
    label_position: np.ndarray
    tom: float
    margin: float


@dataclass(frozen=True)
class DroppedContact:
    """
    A contact that carries load but is not an axis endpoint (not a hull vertex).

    Attributes
    ----------
    index
        0-based index among the config's contacts.
    point
        (3,) the contact point in the base frame [m].
    on_axis
        1-based number of the axis whose edge the point lies on, or None (interior point).
    label_position
        (2,) base-frame (x, y) of its label [m].

    """

    index: int
    point: np.ndarray
    on_axis: Optional[int]
    label_position: np.ndarray


@dataclass(frozen=True)
class PolygonView:
    """
    Everything ``plot_support_polygon`` draws, in the base frame [m].

    Made by ``support_polygon_view``.

    Attributes
    ----------
    robot, posture
        Robot name and the posture drawn.
    tom_norm
        TOM_norm [N·m].
    contacts, contact_names
        (m, 3) every contact of the config in the order given, and a name for each (its link,
        or ``contact k``).
    vertices, vertex_indices
        (n, 3) hull vertices p_1..p_n (axis order) and their indices among ``contacts``.
    vertex_label_positions
        (n, 2) base-frame (x, y) of each vertex label.
    axes
        The n tip-over axes, axis 1 first.
    dropped
        The contacts that are not hull vertices, in config order.
    com, com_ground
        (3,) the whole robot's centre of mass (payloads included, Pinocchio's centerOfMass) and
        its projection along gravity onto the ground plane.
    rest
        The core's result at rest in the posture; ``rest.zmp`` equals ``com_ground``.
    dynamic
        (label, result) of the drawn posture's moving cases.
    mass
        Total mass including payloads [kg].

    """

    robot: str
    posture: str
    tom_norm: float
    contacts: np.ndarray
    contact_names: Tuple[str, ...]
    vertices: np.ndarray
    vertex_indices: np.ndarray
    vertex_label_positions: np.ndarray
    axes: Tuple[AxisView, ...]
    dropped: Tuple[DroppedContact, ...]
    com: np.ndarray
    com_ground: np.ndarray
    rest: StabilityResult
    dynamic: Tuple[Tuple[str, StabilityResult], ...]
    mass: float


def _unit(v: np.ndarray, fallback=(1.0, 0.0)) -> np.ndarray:
    norm = float(np.linalg.norm(v))
    return v / norm if norm > 1e-12 else np.asarray(fallback, dtype=float)


def support_polygon_view(robot: RobotModel, evaluator: StabilityEvaluator,
                         posture: Optional[str] = None,
                         cases: Sequence[Tuple[str, Dict[str, np.ndarray]]] = ()
                         ) -> PolygonView:
    """
    Compute what ``plot_support_polygon`` draws: axis numbering, hull, dropped contacts, CoM, ZMP.

    Parameters
    ----------
    robot, evaluator
        The robot model (with its current payloads) and its core.
    posture
        Reference posture to evaluate; None: every monitored joint at 0.
    cases
        ``(name, evaluate kwargs)`` pairs, as from ``check.standard_cases``; those in this
        posture that move (any non-zero speed, acceleration or platform motion) become
        ``dynamic``, their name without the ``posture, `` prefix.

    """
    polygon = evaluator.polygon
    q = robot.posture(posture) if posture is not None else np.zeros(robot.n_joints)
    rest = evaluator.evaluate(q=q)
    com = evaluator.center_of_mass(q)
    gravity = evaluator.default_gravity
    normal = polygon.normal
    down = float(normal @ gravity)
    # Along gravity onto the ground plane through p_1: com + t g with (com + t g - p_1)·ν = 0.
    com_ground = (com - gravity * float(normal @ (com - polygon.vertices[0])) / down
                  if down < 0.0 else np.full(3, np.nan))

    contacts = polygon.contacts
    vertices = polygon.vertices
    n = polygon.n_axes
    xy = contacts[:, :2]
    size = float(np.ptp(xy, axis=0).max())
    offset = 0.08 * size
    centre = vertices[:, :2].mean(axis=0)
    inward_xy = np.array([_unit(v[:2]) for v in polygon.inward])
    axes = []
    for i in range(n):
        start, end = polygon.edge(i)
        middle = (start[:2] + end[:2]) / 2.0
        axes.append(AxisView(i + 1, start, end, int(polygon.vertex_indices[i]),
                             int(polygon.vertex_indices[(i + 1) % n]),
                             middle - 1.9 * offset * inward_xy[i], float(rest.tom[i]),
                             float(rest.margins[i])))
    # Vertex labels outside the polygon, except at the vertices on the page's left and right
    # (mostly ±y): there a label outside would run off the figure, so it goes inside.
    vertex_labels = []
    for vertex in vertices:
        outward = _unit(vertex[:2] - centre)
        side = abs(float(outward[1])) > 0.8
        vertex_labels.append(vertex[:2] + 0.9 * offset * (-outward if side else outward))
    vertex_labels = np.array(vertex_labels)
    on_hull = {int(k) for k in polygon.vertex_indices}
    dropped = []
    for k, point in enumerate(contacts):
        if k in on_hull:
            continue
        distances = polygon.edge_distances(point)
        edge = int(np.argmin(np.abs(distances)))
        on_axis = edge + 1 if abs(float(distances[edge])) <= _ON_EDGE_TOL else None
        # On an edge: label inside, off the edge; inside: label away from the centre.
        direction = inward_xy[edge] if on_axis is not None else _unit(point[:2] - centre)
        dropped.append(DroppedContact(k, point, on_axis, point[:2] + 0.5 * offset * direction))
    if robot.config.contact_links:
        names = tuple(link for link, _ in robot.config.contact_links)
    else:
        names = tuple(f'contact {k + 1}' for k in range(len(contacts)))

    dynamic = []
    prefix = f'{posture}, '
    for name, state in cases:
        if not np.array_equal(np.asarray(state.get('q'), dtype=float), q):
            continue
        moving = [state.get(key) for key in ('dq', 'ddq', 'twist', 'accel')]
        if not any(value is not None and np.any(value) for value in moving):
            continue
        label = name[len(prefix):] if name.startswith(prefix) else name
        dynamic.append((label, evaluator.evaluate(**state)))
    return PolygonView(robot.config.name, posture if posture is not None else 'all joints 0',
                       float(evaluator.tom_norm), contacts, names, vertices,
                       polygon.vertex_indices, vertex_labels, tuple(axes), tuple(dropped), com,
                       com_ground, rest, tuple(dynamic), robot.total_mass)


# Seen from above with x (forward) up the page and y (left) to the left: a right-handed view
# from +z, so counter-clockwise on the page is counter-clockwise seen from above.
def _page(point) -> Tuple[float, float]:
    return float(point[1]), float(point[0])


def _alignment(outward: np.ndarray) -> Dict[str, str]:
    """Text alignment that keeps a label on the ``outward`` (base-frame x, y) side of its point."""
    right, up = -float(outward[1]), float(outward[0])     # on the page (y grows to the left)
    norm = math.hypot(right, up) or 1.0
    right, up = right / norm, up / norm
    return {'ha': 'left' if right > 0.35 else 'right' if right < -0.35 else 'center',
            'va': 'bottom' if up > 0.5 else 'top' if up < -0.5 else 'center'}


_DYNAMIC_STYLES = (('braking', 'v', '#d62728'), ('rad/s²', 'D', '#2ca02c'),
                   ('rad/s', 's', '#9467bd'))


def plot_support_polygon(path: Path, robot: RobotModel, evaluator: StabilityEvaluator,
                         posture: Optional[str] = None,
                         cases: Sequence[Tuple[str, Dict[str, np.ndarray]]] = ()
                         ) -> PolygonView:
    """
    Draw the support polygon seen from above, its numbered tip-over axes, CoM and ZMPs.

    Base frame B (REP-103), x forward up the page, y left to the left, metres, equal aspect.
    Axis i runs p_i -> p_{i+1} (arrow), numbered as ``tosm_check`` prints them and annotated
    with φ_i at rest; hull vertices filled, contacts dropped from the hull hollow; the projected
    centre of mass and the ZMP at rest (they coincide on flat ground) and the ZMP of each
    moving case in ``cases``.

    Parameters
    ----------
    path
        PNG file to write.
    robot, evaluator, posture, cases
        As for ``support_polygon_view``.

    Returns
    -------
    PolygonView
        What was drawn.

    """
    from matplotlib.lines import Line2D

    view = support_polygon_view(robot, evaluator, posture, cases)
    fig = Figure(figsize=(6.0, 6.0))
    ax = fig.add_subplot(1, 1, 1)
    critical = int(view.rest.critical_axis) + 1
    hull = [_page(v) for v in view.vertices]
    ax.fill([p[0] for p in hull], [p[1] for p in hull], color='#dbe8f5', zorder=0)
    size = float(np.ptp(view.contacts[:, :2], axis=0).max())
    handles = []
    for axis in view.axes:
        colour = '#c0392b' if axis.number == critical else '#1f3b5a'
        (x0, y0), (x1, y1) = _page(axis.start), _page(axis.end)
        ax.plot([x0, x1], [y0, y1], color=colour, lw=2.0, zorder=1)
        # The direction arrow at 60 % of the edge (the label faces the middle).
        middle = np.array([0.4 * x0 + 0.6 * x1, 0.4 * y0 + 0.6 * y1])
        step = 0.06 * size * _unit(np.array([x1 - x0, y1 - y0]))
        ax.annotate('', xy=tuple(middle + step), xytext=tuple(middle - step),
                    arrowprops={'arrowstyle': '-|>', 'color': colour, 'lw': 2.0,
                                'mutation_scale': 16}, zorder=3)
        text = f'axis {axis.number}\n$\\varphi_{{{axis.number}}}$ = {axis.margin:+.3f}'
        if axis.number == critical:
            text += '\ncritical'
        ax.text(*_page(axis.label_position), text, ha='center', va='center', fontsize=8,
                color=colour, fontweight='bold' if axis.number == critical else 'normal',
                bbox={'boxstyle': 'round,pad=0.25', 'fc': 'white', 'ec': colour, 'lw': 0.8},
                zorder=5)
    ax.plot([p[0] for p in hull], [p[1] for p in hull], 'o', color='black', ms=7, zorder=4)
    handles.append(Line2D([], [], ls='none', marker='o', color='black', ms=7,
                          label='hull vertex $p_i$ (axis endpoint), with its contact'))
    for i, (vertex, label) in enumerate(zip(view.vertex_indices, view.vertex_label_positions)):
        align = _alignment(label - view.vertices[i][:2])
        above = {'bottom': (9.0, 0.0), 'top': (0.0, -9.0), 'center': (4.5, -4.5)}[align['va']]
        for text, shift, style in ((f'p{i + 1}', above[0], {'fontsize': 8, 'fontweight': 'bold'}),
                                   (view.contact_names[vertex], above[1], {'fontsize': 6.5})):
            ax.annotate(text, _page(label), xytext=(0.0, shift), textcoords='offset points',
                        ha=align['ha'], va=align['va'], zorder=5, **style)
    for contact in view.dropped:
        ax.plot(*_page(contact.point), 'o', mfc='white', mec='black', mew=1.5, ms=7, zorder=4)
        where = (f'on axis {contact.on_axis}' if contact.on_axis is not None else 'interior')
        ax.text(*_page(contact.label_position),
                f'{view.contact_names[contact.index]} ({where}):\nnot an axis endpoint',
                fontsize=6, style='italic', zorder=5,
                **_alignment(contact.label_position - contact.point[:2]))
    if view.dropped:
        handles.append(Line2D([], [], ls='none', marker='o', mfc='white', mec='black', mew=1.5,
                              ms=7, label='contact dropped from the hull (carries load, '
                                          'not an axis endpoint)'))
    # Base frame B: its origin, and a compass in the lower right corner.
    ax.plot(0.0, 0.0, '+', color='#555555', ms=9, mew=1.0, zorder=2)
    handles.append(Line2D([], [], ls='none', marker='+', color='#555555', ms=9,
                          label='origin of the base frame B'))
    corner = (0.92, 0.07)
    for tip, colour, name, where in (((0.92, 0.17), '#d62728', 'x', (0.92, 0.195)),
                                     ((0.82, 0.07), '#2ca02c', 'y', (0.795, 0.07))):
        ax.annotate('', xy=tip, xytext=corner, xycoords='axes fraction',
                    arrowprops={'arrowstyle': '-|>', 'color': colour, 'lw': 1.5}, zorder=2)
        ax.text(*where, name, color=colour, fontsize=9, ha='center', va='center',
                transform=ax.transAxes, zorder=2)
    com = _page(view.com_ground)
    zmp = _page(view.rest.zmp)
    ax.plot(*com, 'o', mfc='none', mec='#1f77b4', mew=2.0, ms=15, zorder=8)
    ax.plot(*zmp, 'x', color='#1f77b4', mew=2.0, ms=8, zorder=9)
    handles.append(Line2D([], [], ls='none', marker='o', mfc='none', mec='#1f77b4', mew=2.0,
                          ms=11, label=f'centre of mass projected along gravity '
                                       f'({view.com_ground[0]:+.3f}, '
                                       f'{view.com_ground[1]:+.3f}) m'))
    handles.append(Line2D([], [], ls='none', marker='x', color='#1f77b4', mew=2.0, ms=8,
                          label=f'ZMP at rest (= projected CoM on flat ground): '
                                f'φ = {view.rest.margin:+.3f}, critical axis {critical}'))
    for label, result in view.dynamic:
        marker, colour = next(((m, c) for key, m, c in _DYNAMIC_STYLES if key in label),
                              ('^', '#8c564b'))
        text = (f'ZMP, {label}: ({result.zmp[0]:+.3f}, {result.zmp[1]:+.3f}) m, '
                f'φ = {result.margin:+.3f}, critical axis {int(result.critical_axis) + 1}')
        if np.all(np.isfinite(result.zmp)):
            point = _page(result.zmp)
            ax.annotate('', xy=point, xytext=zmp,
                        arrowprops={'arrowstyle': '->', 'color': colour, 'lw': 1.0,
                                    'shrinkA': 0, 'shrinkB': 4}, zorder=6)
            ax.plot(*point, marker, color=colour, ms=7, zorder=7)
        else:
            text = f'ZMP, {label}: undefined (no normal force)'
        handles.append(Line2D([], [], ls='none', marker=marker, color=colour, ms=7, label=text))
    # Square limits around everything drawn (equal aspect).
    drawn = np.array([_page(p) for p in (list(view.vertices) + list(view.contacts)
                                         + [a.label_position for a in view.axes]
                                         + list(view.vertex_label_positions)
                                         + [view.com_ground, view.rest.zmp]
                                         + [r.zmp for _, r in view.dynamic])])
    drawn = drawn[np.isfinite(drawn).all(axis=1)]
    low, high = drawn.min(axis=0), drawn.max(axis=0)
    half = 0.55 * float((high - low).max()) + 0.08 * size
    middle = (low + high) / 2.0
    ax.set_xlim(middle[0] + half, middle[0] - half)      # y grows to the left
    ax.set_ylim(middle[1] - half, middle[1] + half)
    ax.set_aspect('equal', adjustable='box')
    ax.set_xlabel('y [m] (left ←)')
    ax.set_ylabel('x [m] (forward ↑)')
    ax.grid(alpha=0.3)
    ax.tick_params(labelsize=8)
    ax.set_title(f'{view.robot} — posture {view.posture} — TOM_norm {view.tom_norm:.1f} N·m\n'
                 f'seen from above; {view.mass:.1f} kg incl. payloads; '
                 f'axis $i$: $p_i \\to p_{{i+1}}$, counter-clockwise', fontsize=9)
    # Legend below the plot; the figure grows with it (6 in wide, ~6.5 in high).
    line = 0.155                                     # [in] per legend entry
    height = 5.2 + line * len(handles)
    fig.set_size_inches(6.0, height)
    fig.legend(handles=handles, loc='lower center', bbox_to_anchor=(0.5, 0.01), fontsize=7,
               frameon=False)
    fig.subplots_adjust(left=0.11, right=0.97, top=1.0 - 0.5 / height,
                        bottom=(0.62 + line * len(handles)) / height)
    _save_palette_png(fig, path, dpi=110)
    return view


def _save_palette_png(fig: Figure, path: Path, dpi: float) -> None:
    """Write a figure as an 8-bit palette PNG: line art at a third of the RGBA size."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image

    canvas = FigureCanvasAgg(fig)
    fig.set_dpi(dpi)
    canvas.draw()
    image = Image.fromarray(np.asarray(canvas.buffer_rgba())).convert('RGB')
    image.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(
        path, format='PNG', optimize=True)


def plot_admissible(path: Path, title: str,
                    sets: Sequence[Tuple[str, AdmissibleSet]], bound: float = 15.0) -> None:
    """
    Draw admissible planar base accelerations (README R13): sections at α_z = 0.

    Axes a_x (forward, up the page) and a_y (left, to the left) [m/s²], as the support
    polygon's view; one filled polygon per set with its label, and the set's current
    acceleration as an arrow from the origin, a dot at its tip (outlined in red when it is
    outside its set).  Unbounded sets are drawn clipped to ``bound``.
    """
    fig = Figure(figsize=(6.0, 6.0))
    ax = fig.add_subplot(1, 1, 1)
    colours = ('tab:blue', 'tab:orange', 'tab:green', 'tab:purple', 'tab:brown')
    reach = 1.0
    for k, (label, admissible) in enumerate(sets):
        colour = colours[k % len(colours)]
        vertices = admissible.section(bound=bound)
        if len(vertices):
            ring = np.vstack([vertices, vertices[:1]])
            # seen from above: a_y to the left, a_x up
            ax.fill(-ring[:, 1], ring[:, 0], color=colour, alpha=0.15)
            ax.plot(-ring[:, 1], ring[:, 0], color=colour, lw=1.5,
                    label=f'{label}: φ ≥ {admissible.phi_min:g}')
            reach = max(reach, float(np.abs(vertices).max()))
        a = admissible.current
        if np.any(a[:2] != 0.0):
            inside = admissible.contains(a)
            ax.annotate('', xy=(-a[1], a[0]), xytext=(0.0, 0.0),
                        arrowprops={'arrowstyle': '->', 'color': colour, 'lw': 1.5})
            ax.plot([-a[1]], [a[0]], 'o', color=colour, mec='k' if inside else 'red',
                    ms=6, label=f'{label}: current ({a[0]:+.2f}, {a[1]:+.2f}) m/s²'
                    f"{'' if inside else ' — outside'}")
    ax.axhline(0.0, color='0.7', lw=0.5)
    ax.axvline(0.0, color='0.7', lw=0.5)
    ax.set_xlim(1.1 * reach, -1.1 * reach)        # a_y grows to the left
    ax.set_ylim(-1.1 * reach, 1.1 * reach)
    ax.set_aspect('equal')
    ax.set_xlabel('a_y [m/s²] (left ←)')
    ax.set_ylabel('a_x [m/s²] (forward ↑)')
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc='lower left')
    fig.tight_layout()
    _save_palette_png(fig, path, dpi=110)
