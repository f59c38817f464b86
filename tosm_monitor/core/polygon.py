"""
Support polygon geometry: counter-clockwise contact ordering, tip-over axes, distances.

Pure numpy.  All points are in the base frame [m]; the ground plane is the plane through the
contact points, its unit normal ``normal`` points away from the ground (up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ['SupportPolygon', 'convex_hull_ccw']

_COPLANAR_TOL = 1e-3   # [m] largest allowed distance of a contact point from the fitted plane


def convex_hull_ccw(points_2d: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """
    Return the indices of the convex hull of 2-D points, counter-clockwise.

    Andrew's monotone chain, written here because numpy has no hull and a 2-D hull of a handful
    of wheels does not justify a SciPy dependency.  Points on an edge (collinear) are dropped.

    Parameters
    ----------
    points_2d
        (n, 2) coordinates [m].
    tol
        Cross products below this [m²] count as collinear.

    Returns
    -------
    np.ndarray
        Hull vertex indices into ``points_2d``, counter-clockwise, starting at the vertex with
        the smallest (x, y).

    """
    order = sorted(range(len(points_2d)), key=lambda k: (points_2d[k][0], points_2d[k][1]))

    def cross(o: int, a: int, b: int) -> float:
        oa = points_2d[a] - points_2d[o]
        ob = points_2d[b] - points_2d[o]
        return float(oa[0] * ob[1] - oa[1] * ob[0])

    lower: list = []
    for k in order:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], k) <= tol:
            lower.pop()
        lower.append(k)
    upper: list = []
    for k in reversed(order):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], k) <= tol:
            upper.pop()
        upper.append(k)
    return np.array(lower[:-1] + upper[:-1], dtype=int)


@dataclass(frozen=True)
class SupportPolygon:
    """
    The support polygon and its tip-over axes.

    Attributes
    ----------
    contacts
        (m, 3) every ground contact point [m], in the order given.
    vertices
        (n, 3) hull vertices p_1..p_n [m], counter-clockwise seen from above (from +normal).
    vertex_indices
        (n,) index of each vertex in ``contacts``.
    normal
        (3,) unit normal of the ground plane, pointing up.
    axes
        (n, 3) unit tip-over axes a_i = (p_{i+1} - p_i) / |p_{i+1} - p_i| (eq. 12).
    inward
        (n, 3) unit in-plane normals n_i = normal × a_i, pointing into the polygon.
    plucker
        (n, 6) rows L_i = [p_i × a_i, a_i]: TOM_i = L_i · W for a contact wrench
        W = [f; n_O] about the base origin (see ``stability``).
    offsets
        (n,) p_i · n_i [m], so that the distance of x to edge line i is x · n_i - offsets[i].
    lengths
        (n,) edge lengths |p_{i+1} - p_i| [m].
    plane_basis
        (2, 3) orthonormal in-plane axes e_1, e_2 (e_1 × e_2 = normal).
    plane_corners
        The vertices in those axes relative to p_1, as a tuple of (x, y) pairs [m].

    """

    contacts: np.ndarray
    vertices: np.ndarray
    vertex_indices: np.ndarray
    normal: np.ndarray
    axes: np.ndarray
    inward: np.ndarray
    plucker: np.ndarray
    offsets: np.ndarray
    lengths: np.ndarray
    plane_basis: np.ndarray
    plane_corners: tuple

    @classmethod
    def from_points(cls, points: np.ndarray) -> 'SupportPolygon':
        """
        Build the polygon from ground contact points.

        Parameters
        ----------
        points
            (m, 3) contact points in the base frame [m], any order, m >= 3.

        Raises
        ------
        ValueError
            Fewer than three non-collinear points, non-finite values, or points that are not
            coplanar within 1 mm.

        """
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 3:
            raise ValueError(f'need at least three 3-D contact points, got shape {pts.shape}')
        if not np.all(np.isfinite(pts)):
            raise ValueError('contact points must be finite')
        centroid = pts.mean(axis=0)
        _, sing, vt = np.linalg.svd(pts - centroid)
        if sing[1] < 1e-6:
            raise ValueError('contact points are collinear: no support polygon')
        normal = vt[2] if vt[2][2] >= 0 else -vt[2]
        off_plane = np.abs((pts - centroid) @ normal)
        if off_plane.max() > _COPLANAR_TOL:
            raise ValueError(f'contact points are not coplanar (max {off_plane.max():.4f} m '
                             'off their plane)')
        # In-plane 2-D coordinates, right-handed about +normal, so CCW in 2-D is CCW from above.
        e1 = vt[0] - normal * (vt[0] @ normal)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(normal, e1)
        hull = convex_hull_ccw(np.stack([(pts - centroid) @ e1, (pts - centroid) @ e2], axis=1))
        if len(hull) < 3:
            raise ValueError('contact points are collinear: no support polygon')
        first = int(np.argmin(hull))          # number the axes from the first given contact
        hull = np.roll(hull, -first)
        vertices = pts[hull]
        edges = np.roll(vertices, -1, axis=0) - vertices
        lengths = np.linalg.norm(edges, axis=1)
        axes = edges / lengths[:, None]
        inward = np.cross(normal, axes)
        plucker = np.hstack([np.cross(vertices, axes), axes])
        offsets = np.einsum('ik,ik->i', vertices, inward)
        basis = np.stack([e1, e2])
        arrays = (pts, vertices, hull, normal, axes, inward, plucker, offsets, lengths, basis)
        for array in arrays:
            array.setflags(write=False)
        corners = tuple(tuple(c) for c in ((vertices - vertices[0]) @ basis.T).tolist())
        return cls(*arrays, corners)

    @property
    def n_axes(self) -> int:
        """Return the number of tip-over axes (polygon edges)."""
        return len(self.vertices)

    def edge(self, i: int) -> np.ndarray:
        """Return the (2, 3) endpoints p_i, p_{i+1} of tip-over axis ``i`` [m]."""
        return np.stack([self.vertices[i], self.vertices[(i + 1) % self.n_axes]])

    def edge_distances(self, points: np.ndarray) -> np.ndarray:
        """
        Signed in-plane distance of points to every edge line, positive inside [m].

        Parameters
        ----------
        points
            (..., 3) points [m].

        Returns
        -------
        np.ndarray
            (..., n) distances d_i = (x - p_i) · n_i.

        """
        return np.asarray(points, dtype=float) @ self.inward.T - self.offsets

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """
        Signed distance of in-plane points to the polygon boundary, positive inside [m].

        Inside, the distance to the nearest edge line (exact for a convex polygon); outside,
        minus the Euclidean distance to the polygon (points off the plane are projected).

        """
        pts = np.asarray(points, dtype=float)
        d = pts @ self.inward.T - self.offsets
        inside = d.min(axis=-1)
        if pts.ndim == 1:
            return inside if inside >= 0.0 else -self._outside_distance(pts)
        # Outside: distance to the nearest edge segment: |d_i| where the foot of the
        # perpendicular falls on the segment, else the distance to the segment's start
        # (each vertex starts one segment, so the ends are covered too).
        rel = pts[..., None, :] - self.vertices                      # (..., n, 3)
        along = (rel * self.axes).sum(axis=-1)
        height = rel @ self.normal
        to_start = np.sqrt(np.maximum((rel * rel).sum(axis=-1) - height * height, 0.0))
        on_segment = (along >= 0.0) & (along <= self.lengths)
        segment = np.where(on_segment, np.abs(d), to_start)
        return np.where(inside >= 0.0, inside, -segment.min(axis=-1))

    def _outside_distance(self, point: np.ndarray) -> float:
        """
        Return the distance of one point to the polygon boundary [m].

        Scalar loop over the few edges in in-plane coordinates: for a single point it is several
        times faster than the broadcast form above.
        """
        x, y = (self.plane_basis @ (point - self.vertices[0])).tolist()
        corners = self.plane_corners
        best = float('inf')
        for k, (x0, y0) in enumerate(corners):
            x1, y1 = corners[(k + 1) % len(corners)]
            dx, dy = x1 - x0, y1 - y0
            t = min(max(((x - x0) * dx + (y - y0) * dy) / (dx * dx + dy * dy), 0.0), 1.0)
            ex, ey = x - x0 - t * dx, y - y0 - t * dy
            best = min(best, ex * ex + ey * ey)
        return best ** 0.5
