"""Distances to polygon edges and inside tests, numpy and compiled versions."""

import numpy as np

from flock_envs.geometry import (EdgeGrid, inside_polygon, nearest_on_polygon, nearest_on_segments,
                                 ray_crosses, seg_nearest, segments_of)

SQUARE = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
C_SHAPE = np.array([[0, 0], [4, 0], [4, 4], [0, 4], [0, 3], [3, 3], [3, 1], [0, 1]], dtype=float)


def test_nearest_point_on_segment_by_hand():
    a, b = np.array([[0.0, 0.0]]), np.array([[4.0, 0.0]])
    pts = np.array([[1.0, 3.0], [-2.0, 1.0], [6.0, -1.0]])
    near = nearest_on_segments(pts, a, b)[:, 0]
    np.testing.assert_allclose(near, [[1, 0], [0, 0], [4, 0]])  # interior, clamped to each end
    for p, q in zip(pts, near):
        np.testing.assert_allclose(seg_nearest(p[0], p[1], 0.0, 0.0, 4.0, 0.0), q)
    # a zero-length segment is its point
    np.testing.assert_allclose(nearest_on_segments(pts[:1], a, a)[0, 0], [0, 0])


def test_distance_to_polygon_edges():
    pts = np.array([[1.0, 3.0], [1.0, 1.0], [3.0, 3.0], [2.5, 2.0]])
    q, d = nearest_on_polygon(pts, SQUARE)
    np.testing.assert_allclose(d, [1.0, 1.0, np.sqrt(2.0), 0.5])  # inside: distance to the boundary
    np.testing.assert_allclose(q[2], [2, 2])


def test_inside_tests_convex_and_non_convex():
    pts = np.array([[1.0, 1.0], [3.0, 1.0], [-0.5, 1.0]])
    assert inside_polygon(pts, SQUARE).tolist() == [True, False, False]
    # the C-shape's pocket (x < 3, 1 < y < 3) is outside the polygon, its arms inside
    pts = np.array([[1.0, 2.0], [3.5, 2.0], [1.0, 0.5], [1.0, 3.5], [5.0, 2.0]])
    assert inside_polygon(pts, C_SHAPE).tolist() == [False, True, True, True, False]
    # the compiled ray test agrees edge by edge
    for p, inside in zip(pts, inside_polygon(pts, C_SHAPE)):
        crossings = sum(ray_crosses(p[0], p[1], *C_SHAPE[k], *C_SHAPE[(k + 1) % 8]) for k in range(8))
        assert (crossings % 2 == 1) == inside


def test_edge_grid_lists_every_edge_within_reach():
    seg = segments_of([SQUARE + [5.0, 1.0], C_SHAPE, C_SHAPE * 3.0 + [-20.0, 4.0]])
    rng = np.random.default_rng(0)
    for reach in (0.0, 0.7, 4.0):
        grid = EdgeGrid.build(seg, reach)
        points = rng.uniform([-40.0, -15.0], [30.0, 30.0], size=(4000, 2))
        d = np.linalg.norm(nearest_on_segments(points, seg.a, seg.b) - points[:, None, :], axis=-1)
        fx, fy = ((points - grid.origin) / grid.cell).T
        inside = (fx >= 0) & (fy >= 0) & (fx < grid.nx) & (fy < grid.ny)
        assert not (d[~inside] < reach).any()  # off the grid nothing is in reach
        cells = fx[inside].astype(int) * grid.ny + fy[inside].astype(int)
        for row, c in zip(d[inside], cells):
            listed = grid.edges[grid.start[c]:grid.start[c + 1]]
            assert set(np.flatnonzero(row < reach)) <= set(listed)
            assert list(listed) == sorted(listed)  # grouped by polygon, in order
    assert EdgeGrid.build(segments_of([]), 4.0).edges.size == 0
