"""
Support polygon geometry: ordering, axes, distances and Plücker rows.

Every expected value is computed here independently of ``tosm_monitor.core.polygon`` (explicit
2-D geometry, brute-force segment distances, point-force wrenches).
"""

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest

from tosm_monitor.core.polygon import convex_hull_ccw, SupportPolygon

SETTINGS = settings(max_examples=40, deadline=None)


def _rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Return R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch),
                              np.cos(yaw), np.sin(yaw))
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


@st.composite
def convex_polygons(draw):
    """
    Draw a convex polygon in a tilted plane: (ccw vertices (n, 3), rotation, offset).

    Vertices lie on an ellipse at well separated angles (no three nearly collinear).
    """
    n = draw(st.integers(3, 8))
    gaps = np.array(draw(st.lists(st.floats(0.3, 1.0), min_size=n, max_size=n)))
    angles = np.cumsum(gaps / gaps.sum() * 2.0 * np.pi) + draw(st.floats(0.0, 6.3))
    radii = np.array([draw(st.floats(0.2, 1.0)), draw(st.floats(0.2, 1.0))])
    local = np.stack([radii[0] * np.cos(angles), radii[1] * np.sin(angles),
                      np.zeros(n)], axis=1)
    tilt = _rotation(draw(st.floats(-0.4, 0.4)), draw(st.floats(-0.4, 0.4)),
                     draw(st.floats(-3.2, 3.2)))
    offset = np.array([draw(st.floats(-1.0, 1.0)) for _ in range(3)])
    return local @ tilt.T + offset, tilt, offset


def _ccw_turns(vertices: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Return the turn (cross product along the normal) at every vertex of a closed chain."""
    edges = np.roll(vertices, -1, axis=0) - vertices
    return np.cross(edges, np.roll(edges, -1, axis=0)) @ normal


def _segment_distance(point: np.ndarray, start: np.ndarray, end: np.ndarray) -> float:
    """Return the Euclidean distance from a point to a segment (clamped projection)."""
    edge = end - start
    t = np.clip((point - start) @ edge / (edge @ edge), 0.0, 1.0)
    return float(np.linalg.norm(point - (start + t * edge)))


def _brute_signed_distance(polygon: SupportPolygon, point: np.ndarray) -> float:
    """Return the signed distance to the boundary: + inside, - outside (in-plane point)."""
    n = polygon.n_axes
    nearest = min(_segment_distance(point, polygon.vertices[i], polygon.vertices[(i + 1) % n])
                  for i in range(n))
    inside = all((point - polygon.vertices[i]) @ np.cross(
        polygon.normal, polygon.vertices[(i + 1) % n] - polygon.vertices[i]) >= 0.0
        for i in range(n))
    return nearest if inside else -nearest


@SETTINGS
@given(convex_polygons(), st.randoms(use_true_random=False))
def test_vertices_are_ccw_from_any_input_order(drawn, rnd):
    """Order the vertices counter-clockwise about the upward normal, whatever the input order."""
    ccw, tilt, _ = drawn
    order = list(range(len(ccw)))
    rnd.shuffle(order)
    for points in (ccw, ccw[::-1], ccw[order]):
        polygon = SupportPolygon.from_points(points)
        assert polygon.n_axes == len(ccw)
        assert polygon.normal[2] > 0.0
        np.testing.assert_allclose(polygon.normal, tilt[:, 2], atol=1e-9)
        assert np.all(_ccw_turns(polygon.vertices, polygon.normal) > 0.0)
        np.testing.assert_array_equal(polygon.vertices, points[polygon.vertex_indices])
        np.testing.assert_array_equal(polygon.contacts, points)
        assert sorted(polygon.vertex_indices) == list(range(len(ccw)))


@SETTINGS
@given(convex_polygons(), st.randoms(use_true_random=False))
def test_numbering_starts_from_first_given_contact(drawn, rnd):
    """Make p_1 the first given contact and continue counter-clockwise from it."""
    ccw, _, _ = drawn
    order = list(range(len(ccw)))
    rnd.shuffle(order)
    points = ccw[order]
    polygon = SupportPolygon.from_points(points)
    assert polygon.vertex_indices[0] == 0
    first = order[0]
    expected = [(first + k) % len(ccw) for k in range(len(ccw))]
    np.testing.assert_array_equal(polygon.vertices, ccw[expected])


def test_first_given_contact_inside_is_skipped():
    """Start from the first given contact that is a vertex when the first one is interior."""
    points = np.array([[0.0, 0.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0],
                       [-1.0, -1.0, 0.0]])
    polygon = SupportPolygon.from_points(points)
    np.testing.assert_array_equal(polygon.vertex_indices, [1, 2, 3, 4])


@SETTINGS
@given(convex_polygons())
def test_axes_inward_normals_offsets(drawn):
    """Make axes unit edge directions, inward normals unit, in-plane and towards the centroid."""
    ccw, _, _ = drawn
    polygon = SupportPolygon.from_points(ccw)
    n = polygon.n_axes
    centroid = polygon.vertices.mean(axis=0)
    for i in range(n):
        edge = polygon.vertices[(i + 1) % n] - polygon.vertices[i]
        np.testing.assert_allclose(polygon.axes[i], edge / np.linalg.norm(edge), atol=1e-12)
        assert polygon.lengths[i] == pytest.approx(np.linalg.norm(edge), abs=1e-12)
        np.testing.assert_allclose(polygon.edge(i), [polygon.vertices[i],
                                                     polygon.vertices[(i + 1) % n]])
        inward = polygon.inward[i]
        assert np.linalg.norm(inward) == pytest.approx(1.0, abs=1e-12)
        assert abs(inward @ polygon.normal) < 1e-12
        assert abs(inward @ polygon.axes[i]) < 1e-12
        assert (centroid - polygon.vertices[i]) @ inward > 0.0
        # every other vertex is on the inner side of edge i
        for k in range(n):
            if k not in (i, (i + 1) % n):
                assert (polygon.vertices[k] - polygon.vertices[i]) @ inward > 1e-9
        assert polygon.offsets[i] == pytest.approx(polygon.vertices[i] @ inward, abs=1e-12)
        np.testing.assert_allclose(polygon.plucker[i, :3],
                                   np.cross(polygon.vertices[i], polygon.axes[i]), atol=1e-12)
        np.testing.assert_allclose(polygon.plucker[i, 3:], polygon.axes[i], atol=1e-12)


def test_square_by_hand():
    """Check a unit square given clockwise: explicit axes, inward normals and distances."""
    cw = np.array([[1.0, 1.0, 0.0], [1.0, -1.0, 0.0], [-1.0, -1.0, 0.0], [-1.0, 1.0, 0.0]])
    polygon = SupportPolygon.from_points(cw)
    np.testing.assert_allclose(polygon.vertices, cw[[0, 3, 2, 1]])
    np.testing.assert_allclose(polygon.axes, [[-1, 0, 0], [0, -1, 0], [1, 0, 0], [0, 1, 0]],
                               atol=1e-15)
    np.testing.assert_allclose(polygon.inward, [[0, -1, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0]],
                               atol=1e-15)
    point = np.array([0.25, 0.5, 0.3])
    np.testing.assert_allclose(polygon.edge_distances(point), [0.5, 1.25, 1.5, 0.75])
    assert polygon.signed_distance(point) == pytest.approx(0.5)
    # beyond the corner (1, 1): Euclidean distance to the vertex, not to an edge line
    assert polygon.signed_distance(np.array([1.3, 1.4, 0.0])) == pytest.approx(-0.5)
    assert polygon.signed_distance(np.array([1.0, 1.0, 0.0])) == pytest.approx(0.0)
    assert polygon.signed_distance(np.array([3.0, 0.2, -0.7])) == pytest.approx(-2.0)


@SETTINGS
@given(convex_polygons(),
       st.lists(st.tuples(st.floats(-2.5, 2.5), st.floats(-2.5, 2.5), st.floats(-0.5, 0.5)),
                min_size=1, max_size=6))
def test_edge_and_signed_distances(drawn, samples):
    """Match edge-line distances and the signed boundary distance against brute force."""
    ccw, tilt, offset = drawn
    polygon = SupportPolygon.from_points(ccw)
    n = polygon.n_axes
    local = np.array(samples)
    points = local @ tilt.T + offset                  # off-plane component along the normal
    in_plane = points - np.outer((points - offset) @ polygon.normal, polygon.normal)
    distances = polygon.edge_distances(points)
    signed = polygon.signed_distance(points)
    assert distances.shape == (len(points), n)
    assert signed.shape == (len(points),)
    for k, point in enumerate(in_plane):
        for i in range(n):
            start, end = polygon.vertices[i], polygon.vertices[(i + 1) % n]
            edge = end - start
            normal = np.cross(polygon.normal, edge / np.linalg.norm(edge))
            assert distances[k, i] == pytest.approx((point - start) @ normal, abs=1e-12)
        expected = _brute_signed_distance(polygon, point)
        assert signed[k] == pytest.approx(expected, abs=1e-12)
        if expected > 0.0:
            assert signed[k] == pytest.approx(distances[k].min(), abs=1e-12)


@SETTINGS
@given(convex_polygons(), st.floats(0.01, 1.0), st.floats(-1.0, 1.0))
def test_signed_distance_near_vertices(drawn, depth, spread):
    """Measure points in a vertex's outer cone by their Euclidean distance to that vertex."""
    ccw, _, _ = drawn
    polygon = SupportPolygon.from_points(ccw)
    n = polygon.n_axes
    for i in range(n):
        before = polygon.inward[i - 1]
        after = polygon.inward[i]
        # inside the normal cone at vertex i: a convex combination of the outward normals
        weight = 0.5 * (1.0 + spread)
        direction = -(weight * before + (1.0 - weight) * after)
        direction /= np.linalg.norm(direction)
        point = polygon.vertices[i] + depth * direction
        assert polygon.signed_distance(point) == pytest.approx(-depth, abs=1e-12)


@SETTINGS
@given(convex_polygons(), st.data())
def test_plucker_rows_give_normal_force_moments(drawn, data):
    """Give TOM_i = L_i · W = sum_k N_k d_ik for point forces on the contacts (friction too)."""
    ccw, tilt, offset = drawn
    interior = ccw.mean(axis=0)                       # inside any convex polygon
    contacts = np.vstack([ccw, interior])
    polygon = SupportPolygon.from_points(contacts)
    assert polygon.n_axes == len(ccw)
    assert len(contacts) - 1 not in polygon.vertex_indices
    m = len(contacts)
    normal_forces = np.array(data.draw(st.lists(st.floats(0.0, 500.0), min_size=m,
                                                max_size=m)))
    friction = np.array(data.draw(st.lists(st.floats(-100.0, 100.0), min_size=2 * m,
                                           max_size=2 * m))).reshape(m, 2)
    nu = polygon.normal
    tangent_1 = tilt[:, 0]
    tangent_2 = tilt[:, 1]
    wrench = np.zeros(6)
    for k in range(m):
        force = (normal_forces[k] * nu + friction[k, 0] * tangent_1
                 + friction[k, 1] * tangent_2)
        wrench += np.concatenate([force, np.cross(contacts[k], force)])
    tom = polygon.plucker @ wrench
    n = polygon.n_axes
    for i in range(n):
        start = polygon.vertices[i]
        edge = polygon.vertices[(i + 1) % n] - start
        normal = np.cross(nu, edge / np.linalg.norm(edge))
        expected = sum(normal_forces[k] * ((contacts[k] - start) @ normal) for k in range(m))
        assert tom[i] == pytest.approx(expected, abs=1e-9 * (1.0 + normal_forces.sum()))
        assert tom[i] >= -1e-9 * (1.0 + normal_forces.sum())


def test_interior_and_edge_points_are_not_vertices():
    """Drop interior contacts and contacts on an edge from the vertices, keep them in contacts."""
    points = np.array([[0.5, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 1.0, 0.0],
                       [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.1, 0.2, 0.0]])
    polygon = SupportPolygon.from_points(points)
    assert sorted(polygon.vertex_indices) == [1, 3, 4, 5]
    assert polygon.n_axes == 4
    assert len(polygon.contacts) == 7


@pytest.mark.parametrize('points, message', [
    ([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], 'at least three'),
    ([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], 'at least three'),
    ([0.0, 0.0, 0.0], 'at least three'),
    ([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [2.0, 2.0, 0.0], [3.0, 3.0, 0.0]], 'collinear'),
    ([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0 + 1e-8, 1e-12, 0.0]], 'collinear'),
    ([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.01]], 'coplanar'),
    ([[0.0, 0.0, 0.0], [1.0, 0.0, np.nan], [0.0, 1.0, 0.0]], 'finite'),
    ([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, np.inf, 0.0]], 'finite'),
])
def test_invalid_points_raise(points, message):
    """Refuse too few, collinear, non-coplanar and non-finite contact points."""
    with pytest.raises(ValueError, match=message):
        SupportPolygon.from_points(np.array(points, dtype=float))


def test_coplanar_within_tolerance_is_accepted():
    """Accept contacts that are off their common plane by less than 1 mm."""
    points = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0008]]
    polygon = SupportPolygon.from_points(points)
    assert polygon.n_axes == 4


def test_arrays_are_read_only():
    """Freeze the polygon's arrays so a caller cannot corrupt the axes."""
    polygon = SupportPolygon.from_points([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    with pytest.raises(ValueError):
        polygon.axes[0, 0] = 2.0


def test_convex_hull_ccw_two_d():
    """Return the hull counter-clockwise from the lowest (x, y), without collinear points."""
    points = np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 0.0], [2.0, 2.0], [0.0, 2.0],
                       [1.0, 1.0]])
    np.testing.assert_array_equal(convex_hull_ccw(points), [0, 1, 3, 4])
