"""The procedural scenario family ``random``: a new map per layout seed, always solvable.

Each map has the paper's three elements (Sec. V) in a random order along the route from
the start region (as in ``tunnel``) to the target:

* ``wall``: a wall spanning the arena with one passage (position, width, length, and,
  one time in two, a funnel mouth towards the start);
* ``non_convex``: a C, U or L shape (orientation, depth, the direction its pocket opens);
* ``convex``: one to three convex polygons;

plus, optionally, up to two irregular non-convex barriers (star-shaped polygons)
anywhere along the route. Every map is checked solvable: a 4-connected flood fill over a
1 m grid of the cells farther than the robots' clearance (``robot_radius`` plus
``collision_distance``, plus half a cell) from every edge and outside every obstacle
must join the start region to the target. A map that fails is redrawn from the same
generator (so a layout seed always gives the same map) and the rejection is recorded
in ``Scenario.info`` (``rejected_draws``, ``rejections``);
:func:`rejected_draws` reports them per layout seed.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from ..geometry import inside_polygon, segment_distance, segments_of
from ..params import SimConfig
from .builtin import _rect, start_region
from .grid import GRID_CELL, flood_fill, free_grid
from .model import Scenario, layout_rng

#: Slots along x for the three elements (m): [SLOT_X0 + k * SLOT_W, SLOT_X0 + (k + 1) * SLOT_W].
SLOT_X0, SLOT_W = 35.0, 30.0
X_RIGHT = 150.0
WALL_T = 2.0
MAX_DRAWS = 50
ELEMENTS = ("wall", "non_convex", "convex")


def _rotate(poly: np.ndarray, angle: float, centre: np.ndarray) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return (poly - centre) @ np.array([[c, s], [-s, c]]) + centre


def _wall(rng: np.random.Generator, x0: float, half_h: float) -> tuple[list[np.ndarray], dict]:
    length = rng.uniform(4.0, 15.0)
    xw = rng.uniform(x0 + 2.0, x0 + SLOT_W - 2.0 - length)
    width = rng.uniform(4.0, 10.0)
    yc = rng.uniform(-15.0, 15.0)
    lo, hi = yc - width / 2.0, yc + width / 2.0
    funnel = bool(rng.random() < 0.5) and length > 5.0
    desc = {"element": "wall", "x": round(xw, 3), "length": round(length, 3), "passage_y": round(yc, 3),
            "passage_width": round(width, 3), "funnel": funnel}
    if funnel:
        mouth = rng.uniform(width + 6.0, width + 20.0)
        flen = rng.uniform(3.0, min(10.0, length - 1.0))
        mlo = max(yc - mouth / 2.0, -half_h + 2.0)
        mhi = min(yc + mouth / 2.0, half_h - 2.0)
        lower = [[xw, -half_h], [xw + length, -half_h], [xw + length, lo], [xw + flen, lo], [xw, min(mlo, lo)]]
        upper = [[xw, max(mhi, hi)], [xw + flen, hi], [xw + length, hi], [xw + length, half_h], [xw, half_h]]
        desc.update(mouth_width=round(mhi - mlo, 3), funnel_length=round(flen, 3))
    else:
        lower = [[xw, -half_h], [xw + length, -half_h], [xw + length, lo], [xw, lo]]
        upper = [[xw, hi], [xw + length, hi], [xw + length, half_h], [xw, half_h]]
    return [np.array(lower), np.array(upper)], desc


def _non_convex(rng: np.random.Generator, x0: float) -> tuple[list[np.ndarray], dict]:
    shape = str(rng.choice(["C", "U", "L"]))
    t = rng.uniform(2.0, 4.0)  # arm thickness
    if shape == "C":  # tall, pocket opening towards local -x
        W, H = rng.uniform(8.0, 12.0), rng.uniform(14.0, 22.0)
    elif shape == "U":  # deep pocket
        W, H = rng.uniform(12.0, 18.0), rng.uniform(10.0, 14.0)
    else:
        W, H = rng.uniform(8.0, 16.0), rng.uniform(8.0, 16.0)
    if shape in ("C", "U"):
        depth = rng.uniform(0.4, 0.8) * W
        depth = min(depth, W - 2.0)
        poly = np.array([[0, 0], [W, 0], [W, H], [0, H], [0, H - t], [depth, H - t], [depth, t], [0, t]], float)
        opens = math.pi  # local pocket opening direction: -x
    else:
        depth = min(W, H) - t
        poly = np.array([[0, 0], [W, 0], [W, t], [t, t], [t, H], [0, H]], float)
        opens = math.pi / 4  # the inner corner faces +x +y
    angle = rng.uniform(-math.pi, math.pi)
    centre = np.array([W / 2.0, H / 2.0])
    cx = rng.uniform(x0 + 8.0, x0 + SLOT_W - 8.0)
    cy = rng.uniform(-6.0, 6.0)
    poly = _rotate(poly, angle, centre) - centre + [cx, cy]
    direction = math.degrees((opens + angle + math.pi) % (2 * math.pi) - math.pi)
    return [poly], {"element": "non_convex", "shape": shape, "centre": [round(cx, 3), round(cy, 3)],
                    "orientation_deg": round(math.degrees(angle), 3), "depth": round(depth, 3),
                    "pocket_opens_deg": round(direction, 3)}


def _convex(rng: np.random.Generator, x0: float) -> tuple[list[np.ndarray], dict]:
    count = int(rng.integers(1, 4))
    polys, placed = [], []
    for _ in range(count):
        for _try in range(20):
            radius = rng.uniform(2.5, 7.0)
            cx = rng.uniform(x0 + radius, x0 + SLOT_W - radius)
            cy = rng.uniform(-15.0, 15.0)
            if all(math.hypot(cx - px, cy - py) > radius + pr + 3.0 for px, py, pr in placed):
                break
        else:
            continue
        k = int(rng.integers(3, 9))  # vertices on an ellipse, in angular order: convex
        angles = (np.arange(k) + rng.uniform(-0.3, 0.3, k)) * (2 * math.pi / k) + rng.uniform(0, 2 * math.pi)
        stretch = rng.uniform(0.6, 1.0)  # an ellipse: still convex
        polys.append(np.stack([cx + radius * np.cos(angles), cy + stretch * radius * np.sin(angles)], axis=1))
        placed.append((cx, cy, radius))
    return polys, {"element": "convex", "count": len(polys),
                   "centres": [[round(x, 3), round(y, 3)] for x, y, _ in placed]}


def _barriers(rng: np.random.Generator, half_h: float) -> tuple[list[np.ndarray], dict]:
    count = int(rng.integers(0, 3))
    polys = []
    for _ in range(count):
        m = int(rng.integers(6, 11))
        rho = rng.uniform(3.0, 6.0)
        # evenly spaced angles, jittered by under half a gap: every gap < pi, so the polygon
        # is star-shaped around its centre, hence simple
        angles = (np.arange(m) + rng.uniform(-0.4, 0.4, m)) * (2 * math.pi / m) + rng.uniform(0, 2 * math.pi)
        radii = rng.uniform(0.35, 1.0, len(angles)) * rho
        cx = rng.uniform(SLOT_X0 + 6.0, SLOT_X0 + 3 * SLOT_W - 6.0)
        cy = rng.uniform(-half_h + 8.0, half_h - 8.0)
        if len(angles) >= 3:  # star-shaped around its centre: simple, usually non-convex
            polys.append(np.stack([cx + radii * np.cos(angles), cy + radii * np.sin(angles)], axis=1))
    return polys, {"element": "barriers", "count": len(polys)}


def solvable(scenario: Scenario, clearance: float, cell: float = GRID_CELL) -> tuple[bool, str]:
    """Is there a path from the start region to the target keeping ``clearance`` from every edge?

    Flood fill (4-connected: cells that share only a corner are not joined) over a
    ``cell``-m grid of the arena's free cells (:func:`free_grid`): cells outside every
    obstacle whose centre is farther than ``clearance + cell / 2`` from every edge (so the
    polyline through side-adjacent free centres keeps the clearance).

    Returns:
        ``(ok, reason)``; ``reason`` says what failed.
    """
    xs, ys, free = free_grid(scenario, clearance, cell)
    gx, gy = xs[:, None], ys[None, :]
    in_start = (gx >= scenario.start_low[0]) & (gx <= scenario.start_high[0]) \
        & (gy >= scenario.start_low[1]) & (gy <= scenario.start_high[1])
    in_target = (gx - scenario.target[0]) ** 2 + (gy - scenario.target[1]) ** 2 <= scenario.target_radius ** 2
    if not (in_start & free).any():
        return False, "no free cell in the start region"
    if not (in_target & free).any():
        return False, "no free cell in the target"
    if not (flood_fill(free, in_start) & in_target).any():
        return False, "no path from the start region to the target"
    blocked = in_start & ~free
    if blocked.any():
        return False, "an obstacle reaches into the start region"
    return True, ""


def _draw(n_agents: int, config: SimConfig, rng: np.random.Generator) -> tuple[Scenario, dict]:
    start_low, start_high = start_region(n_agents, config)
    height = start_high[1] - start_low[1]
    half_h = max(30.0, height / 2.0 + 5.0)
    x_left = start_low[0] - 5.0
    t = WALL_T
    walls = [_rect(x_left - t, -half_h - t, X_RIGHT + t, -half_h), _rect(x_left - t, half_h, X_RIGHT + t, half_h + t),
             _rect(x_left - t, -half_h, x_left, half_h), _rect(X_RIGHT, -half_h, X_RIGHT + t, half_h)]
    order = [ELEMENTS[k] for k in rng.permutation(3)]
    polys, kinds, parts = list(walls), ["wall"] * 4, []
    for slot, element in enumerate(order):
        x0 = SLOT_X0 + slot * SLOT_W
        if element == "wall":
            new, desc = _wall(rng, x0, half_h)
            kind = "tunnel"
        elif element == "non_convex":
            new, desc = _non_convex(rng, x0)
            kind = "non_convex"
        else:
            new, desc = _convex(rng, x0)
            kind = "convex"
        desc["slot"] = slot
        polys += new
        kinds += [kind] * len(new)
        parts.append(desc)
    new, desc = _barriers(rng, half_h)
    polys += new
    kinds += ["barrier"] * len(new)
    parts.append(desc)
    target = np.array([rng.uniform(135.0, 142.0), rng.uniform(-10.0, 10.0)])
    radius = float(rng.uniform(5.0, 7.0))
    sc = Scenario.from_polygons("random", polys, start_low, start_high, target, radius, kinds=kinds,
                                bounds=(x_left - t, -half_h - t, X_RIGHT + t, half_h + t),
                                check_layout=False)  # solvable() below checks more strictly
    return sc, {"order": order, "elements": parts}


def _valid(n_agents: int, config: SimConfig, rng: np.random.Generator,
           clearance: float) -> tuple[Scenario | None, dict, str]:
    """One draw and its checks: ``(scenario, info, "")`` or ``(None, {}, reason)``."""
    try:
        sc, info = _draw(n_agents, config, rng)
    except ValueError as exc:  # a generated polygon failed its checks
        return None, {}, str(exc)
    why = _overlaps(sc.obstacles, 4)
    if why:
        return None, {}, why
    ok, why = solvable(sc, clearance)
    return (sc, info, "") if ok else (None, {}, why)


def _overlaps(polys: Sequence[np.ndarray], first: int) -> str:
    """Why two generated obstacles (index >= ``first``) overlap, or ``""``."""
    for i in range(first, len(polys)):
        for j in range(first, i):
            a, b = polys[i], polys[j]
            if (a[:, 0].max() < b[:, 0].min() or b[:, 0].max() < a[:, 0].min()
                    or a[:, 1].max() < b[:, 1].min() or b[:, 1].max() < a[:, 1].min()):
                continue
            if inside_polygon(a, b).any() or inside_polygon(b, a).any():
                return f"obstacles {j} and {i} overlap"
            seg = segments_of([a])
            other = segments_of([b])
            if (segment_distance(seg.a, seg.b, other.a, other.b) == 0.0).any():
                return f"obstacles {j} and {i} overlap"
    return ""


def random_layout(n_agents: int, config: SimConfig, rng: np.random.Generator | None = None) -> Scenario:
    """One map of the ``random`` family, drawn from ``rng`` (default: layout seed 0).

    Redraws from the same generator until the map is solvable and its generated
    obstacles do not overlap (at most :data:`MAX_DRAWS` draws); the rejected draws and
    their reasons are in ``info["rejected_draws"]`` / ``info["rejections"]``, the
    elements in ``info["order"]`` / ``info["elements"]``.

    Raises:
        RuntimeError: no valid map in :data:`MAX_DRAWS` draws.
    """
    if rng is None:
        rng = layout_rng(0)
    clearance = config.clearance
    rejections: list[str] = []
    for _ in range(MAX_DRAWS):
        sc, info, why = _valid(n_agents, config, rng, clearance)
        if sc is not None:
            sc.info.update(info, rejected_draws=len(rejections), rejections=rejections)
            return sc
        rejections.append(why)
    raise RuntimeError(f"random layout: no solvable map in {MAX_DRAWS} draws ({rejections[-3:]})")


def rejected_draws(seeds: Sequence[int], n_agents: int = 20, config: SimConfig | None = None,
                   spec: Any = "random") -> dict[int, list[str]]:
    """``{layout seed: reasons}`` for the seeds whose first draw(s) were rejected and redrawn."""
    from .registry import resolve_layouts

    cfg = SimConfig() if config is None else config
    out = {}
    for s, sc in zip(seeds, resolve_layouts(spec, n_agents, cfg, list(seeds))):
        if sc.info.get("rejected_draws"):
            out[int(s)] = list(sc.info["rejections"])
    return out
