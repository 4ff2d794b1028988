"""Packing the layouts of a batch into flat arrays for the compiled kernels."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

from ..geometry import segments_of
from ..params import route_key
from .model import Scenario


@dataclass(frozen=True)
class LayoutBatch:
    """The obstacle data of a batch whose members may fly different layouts, for the kernels.

    The ``L`` distinct layouts' edges, polygons and edge grids are concatenated; member
    ``b`` flies layout ``member[b]`` and its kernels read only that layout's slices, so a
    member's result never depends on the rest of the batch. With one layout (``L = 1``)
    the arrays are that scenario's own.
    """

    layouts: tuple[Scenario, ...]  # (L,) the distinct layouts, by first appearance
    member: np.ndarray  # (B,) int64: layout of each batch member
    seg_a: np.ndarray  # (S, 2) float64: every layout's edges, layout after layout
    seg_b: np.ndarray  # (S, 2) float64
    normal: np.ndarray  # (S, 2) float64: unit outward normals
    seg_poly: np.ndarray  # (S,) int64: global polygon index of each edge
    poly_start: np.ndarray  # (P + 1,) int64: edges of global polygon p are poly_start[p]:poly_start[p + 1]
    bbox: np.ndarray  # (P, 4) float64: xmin, ymin, xmax, ymax of each polygon
    layout_poly: np.ndarray  # (L + 1,) int64: polygons of layout l are layout_poly[l]:layout_poly[l + 1]
    layout_seg: np.ndarray  # (L + 1,) int64: edges of layout l are layout_seg[l]:layout_seg[l + 1]
    target: np.ndarray  # (L, 2) float64
    target_radius: np.ndarray  # (L,) float64
    grid_origin: np.ndarray  # (L, 2) float64: each layout's EdgeGrid ...
    grid_cell: np.ndarray  # (L,) float64
    grid_nx: np.ndarray  # (L,) int64
    grid_ny: np.ndarray  # (L,) int64
    grid_first: np.ndarray  # (L,) int64: offset of layout l's cell 0 in grid_start
    grid_start: np.ndarray  # (sum_l (C_l + 1),) int64: into grid_edges
    grid_edges: np.ndarray  # (K,) int64: global edge indices
    reach: float
    mv_a: np.ndarray  # (E, 2) float64: edges of every moving obstacle, in its own frame
    mv_b: np.ndarray  # (E, 2) float64
    mv_normal: np.ndarray  # (E, 2) float64
    mv_start: np.ndarray  # (M + 1,) int64: edges of moving obstacle m are mv_start[m]:mv_start[m + 1]
    mv_bbox: np.ndarray  # (M, 4) float64: its bounding box in its own frame
    mv_kind: np.ndarray  # (M,) int64: index into geometry.MOTIONS
    mv_par: np.ndarray  # (M, 6) float64: motion parameters (MovingObstacle.params)
    layout_mv: np.ndarray  # (L + 1,) int64: moving obstacles of layout l are layout_mv[l]:layout_mv[l + 1]
    flow_par: np.ndarray  # (F, 6) float64: every layout's flow channels (FlowChannel.params)
    layout_flow: np.ndarray  # (L + 1,) int64: flow channels of layout l are layout_flow[l]:layout_flow[l + 1]
    # each layout's RouteField (none, all empty, when route == 0): cell (i, j) of layout l is
    # row route_first[l] + i * route_ny[l] + j of route_way
    route_origin: np.ndarray  # (L, 2) float64
    route_cell: np.ndarray  # (L,) float64
    route_nx: np.ndarray  # (L,) int64
    route_ny: np.ndarray  # (L,) int64
    route_first: np.ndarray  # (L,) int64
    route_way: np.ndarray  # (W, 2) float64: waypoints (NaN: none)
    # what the fields were built for (SimConfig.route_key): lookahead (m; 0: no fields),
    # clearance (m), margin (m) and margin cost
    route: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    @classmethod
    def of(cls, layouts: "Scenario | Sequence[Scenario]", batch_size: int | None = None,
           reach: float = 4.0, route: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)) -> "LayoutBatch":
        """From one scenario for every member (``batch_size`` of them) or one per member.

        ``route`` (``SimConfig.route_key``: lookahead, clearance, margin, margin cost) with a
        lookahead > 0 packs each layout's :meth:`Scenario.route_field` of those settings for the
        target term along the way (``SimConfig.route_lookahead``)."""
        if isinstance(layouts, Scenario):
            per_member = (layouts,) * (1 if batch_size is None else batch_size)
        else:
            per_member = tuple(layouts)
        index: dict[int, int] = {}
        distinct: list[Scenario] = []
        member = np.empty(len(per_member), dtype=np.int64)
        for b, sc in enumerate(per_member):
            if id(sc) not in index:
                index[id(sc)] = len(distinct)
                distinct.append(sc)
            member[b] = index[id(sc)]
        seg_off, poly_off, grids = 0, 0, []
        a, bb, nrm, spoly, pstart, bbox, lpoly, lseg = [], [], [], [], [np.zeros(1, np.int64)], [], [0], [0]
        g_first, g_start, g_edges, k_off, c_off = [], [], [], 0, 0
        for sc in distinct:
            seg = sc.segments
            a.append(seg.a)
            bb.append(seg.b)
            nrm.append(seg.normal)
            spoly.append(seg.poly + poly_off)
            pstart.append(seg.start[1:] + seg_off)
            bbox.append(seg.bbox.reshape(-1, 4))
            grid = sc.edge_grid(reach)
            grids.append(grid)
            g_first.append(c_off)
            g_start.append(grid.start + k_off)
            g_edges.append(grid.edges + seg_off)
            c_off += len(grid.start)
            k_off += len(grid.edges)
            seg_off += len(seg.a)
            poly_off += seg.n_polygons
            lpoly.append(poly_off)
            lseg.append(seg_off)
        cat = np.concatenate
        movers = [m for sc in distinct for m in sc.moving]
        mseg = segments_of([m.shape for m in movers])
        layout_mv = np.cumsum([0] + [len(sc.moving) for sc in distinct]).astype(np.int64)
        if not (isinstance(route, tuple) and len(route) == 4):
            raise TypeError(f"LayoutBatch.of: route must be SimConfig.route_key, a tuple (lookahead, clearance, "
                            f"margin, margin_cost), got {route!r}")
        route = route_key(*route)
        fields = [sc.route_of(route) for sc in distinct] if route[0] > 0 else []
        rows = np.cumsum([0] + [f.nx * f.ny for f in fields]).astype(np.int64)
        return cls(layouts=tuple(distinct), member=member,
                   route_origin=np.array([f.origin for f in fields], dtype=np.float64).reshape(-1, 2),
                   route_cell=np.array([f.cell for f in fields], dtype=np.float64),
                   route_nx=np.array([f.nx for f in fields], dtype=np.int64),
                   route_ny=np.array([f.ny for f in fields], dtype=np.int64), route_first=rows[:-1],
                   route_way=np.ascontiguousarray(cat([f.way for f in fields]) if fields else np.empty((0, 2))),
                   route=route,
                   mv_a=np.ascontiguousarray(mseg.a.reshape(-1, 2)), mv_b=np.ascontiguousarray(mseg.b.reshape(-1, 2)),
                   mv_normal=np.ascontiguousarray(mseg.normal.reshape(-1, 2)), mv_start=mseg.start.astype(np.int64),
                   mv_bbox=np.ascontiguousarray(mseg.bbox.reshape(-1, 4)),
                   mv_kind=np.array([m.motion_index for m in movers], dtype=np.int64),
                   mv_par=np.array([m.params for m in movers], dtype=np.float64).reshape(-1, 6),
                   layout_mv=layout_mv,
                   flow_par=np.array([f.params for sc in distinct for f in sc.flows], dtype=np.float64).reshape(-1, 6),
                   layout_flow=np.cumsum([0] + [len(sc.flows) for sc in distinct]).astype(np.int64),
                   seg_a=np.ascontiguousarray(cat(a).reshape(-1, 2)),
                   seg_b=np.ascontiguousarray(cat(bb).reshape(-1, 2)),
                   normal=np.ascontiguousarray(cat(nrm).reshape(-1, 2)), seg_poly=cat(spoly).astype(np.int64),
                   poly_start=cat(pstart).astype(np.int64), bbox=np.ascontiguousarray(cat(bbox)),
                   layout_poly=np.array(lpoly, dtype=np.int64), layout_seg=np.array(lseg, dtype=np.int64),
                   target=np.array([sc.target for sc in distinct], dtype=np.float64).reshape(-1, 2),
                   target_radius=np.array([sc.target_radius for sc in distinct], dtype=np.float64),
                   grid_origin=np.array([g.origin for g in grids], dtype=np.float64).reshape(-1, 2),
                   grid_cell=np.array([g.cell for g in grids], dtype=np.float64),
                   grid_nx=np.array([g.nx for g in grids], dtype=np.int64),
                   grid_ny=np.array([g.ny for g in grids], dtype=np.int64),
                   grid_first=np.array(g_first, dtype=np.int64), grid_start=cat(g_start).astype(np.int64),
                   grid_edges=cat(g_edges).astype(np.int64), reach=float(reach))


class LayoutArrays(NamedTuple):
    """The arrays of a :class:`LayoutBatch` as one argument of the compiled kernels.

    A numba-compatible named tuple: the kernels read each array by name. The fields and
    their shapes are the :class:`LayoutBatch` attributes of the same names.
    """

    member: np.ndarray  # (B,) int64: layout of each batch member
    seg_a: np.ndarray  # (S, 2) float64: the static edges
    seg_b: np.ndarray  # (S, 2) float64
    normal: np.ndarray  # (S, 2) float64: unit outward normals
    seg_poly: np.ndarray  # (S,) int64: global polygon of each edge
    poly_start: np.ndarray  # (P + 1,) int64: edges of each polygon
    bbox: np.ndarray  # (P, 4) float64: bounding box of each polygon
    layout_poly: np.ndarray  # (L + 1,) int64: polygons of each layout
    layout_seg: np.ndarray  # (L + 1,) int64: edges of each layout
    target: np.ndarray  # (L, 2) float64
    target_radius: np.ndarray  # (L,) float64
    grid_origin: np.ndarray  # (L, 2) float64: each layout's edge grid ...
    grid_cell: np.ndarray  # (L,) float64
    grid_nx: np.ndarray  # (L,) int64
    grid_ny: np.ndarray  # (L,) int64
    grid_first: np.ndarray  # (L,) int64
    grid_start: np.ndarray  # (sum_l (C_l + 1),) int64
    grid_edges: np.ndarray  # (K,) int64
    mv_a: np.ndarray  # (E, 2) float64: moving-obstacle edges, in their own frames
    mv_b: np.ndarray  # (E, 2) float64
    mv_normal: np.ndarray  # (E, 2) float64
    mv_start: np.ndarray  # (M + 1,) int64: edges of each moving obstacle
    mv_bbox: np.ndarray  # (M, 4) float64
    mv_kind: np.ndarray  # (M,) int64: index into geometry.MOTIONS
    mv_par: np.ndarray  # (M, 6) float64: motion parameters
    layout_mv: np.ndarray  # (L + 1,) int64: moving obstacles of each layout
    flow_par: np.ndarray  # (F, 6) float64: flow channels (FlowChannel.params)
    layout_flow: np.ndarray  # (L + 1,) int64: flow channels of each layout
    route_origin: np.ndarray  # (L, 2) float64: each layout's route field (empty without one) ...
    route_cell: np.ndarray  # (L,) float64
    route_nx: np.ndarray  # (L,) int64
    route_ny: np.ndarray  # (L,) int64
    route_first: np.ndarray  # (L,) int64
    route_way: np.ndarray  # (W, 2) float64

    @classmethod
    def of(cls, layouts: LayoutBatch) -> "LayoutArrays":
        """The arrays of ``layouts``, by field name."""
        return cls(*(getattr(layouts, name) for name in cls._fields))
