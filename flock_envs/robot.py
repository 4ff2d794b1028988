"""The rule model for ONE robot, from what a robot has: its own fix and its neighbours' messages.

:class:`RobotController` is what a real robot (or a robot in another simulator) runs: plain
numpy, no batch arrays and no compiled kernels. It computes the five rule vectors of eq. (1)
and the context of :mod:`flock_envs.sensing` for one robot, asks a rule *model* for the
velocity change (the paper's 20-weight model: :class:`RuleModel`) and applies the action
layer's acceleration limit, so that under ideal conditions its result equals the batched
simulator's for that robot (``tests/test_robot_controller.py`` flies whole episodes both ways
and holds them to 1e-9 m/s; the controller sums in numpy's order and the kernel in neighbour
order, so the two agree to rounding, not bit for bit).

Two ways to call it:

* stateless, :meth:`RobotController.command`: ``dv = ctl.command(position, velocity,
  neighbours, t)`` with ``neighbours`` a ``(k, 4)`` array ``[x, y, vx, vy]`` of the robots
  whose messages it received (it applies its own ranges);
* stateful, :meth:`RobotController.receive` then :meth:`RobotController.step`: messages carry
  time stamps; late ones are dead-reckoned (``delay_compensation``), stale ones forgotten,
  and perception is held between refreshes (``sense_period``), as the simulator's realism
  options do.

Only :mod:`numpy` and the pure-Python parts of the package (configs, scenarios as data, rule
sets) are used: the geometry below is small numpy twins of the kernels' scalar functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from .decision import dv_limited
from .geometry import motion_offset
from .params import N_RULES, N_TERMS, RULES, TERMS, SimConfig, as_real_array, validate_weights
from .rulesets import RuleSet, ruleset
from .scenarios import Scenario, ScenarioSpec, layout_rng, resolve_scenario

#: Context codes, indices into ``params.RULES`` (the same as ``flock_envs.sensing``'s).
FREE_FLIGHT, OBSTACLE_SIDE, CONFINED, NEAR_TARGET = (RULES.index(name) for name in
                                                     ("free_flight", "obstacle_side", "confined", "near_target"))
#: Rule-vector rows of :attr:`RobotPercept.features`, indices into ``params.TERMS``.
REPULSION, ALIGNMENT, ATTRACTION, OBSTACLE_AVOIDANCE, TARGET = (TERMS.index(name) for name in (
    "repulsion", "alignment", "attraction", "obstacle_avoidance", "target"))


@dataclass(frozen=True)
class RobotPercept:
    """What one robot senses at one instant: the input of a rule model.

    Attributes:
        features: ``(5, 2)`` the rule vectors of eq. (1), in ``params.TERMS`` order.
        context: the context rule, an index into ``params.RULES``.
        position, velocity: ``(2,)`` the robot's own fix.
        neighbours: ``(k, 4)`` ``[x, y, vx, vy]`` of the neighbours it perceived (after its
            ranges were applied: those within ``r_attraction``), for models that want more
            than the five rule vectors.
        t: the time it was sensed at (s).
        walls: ``(m, 4)`` per obstacle within R3: the robot minus its nearest point (in the
            obstacle's frame) and that edge's outward normal ``[ex, ey, nx, ny]`` (for models that
            brake before walls, such as ``gflock-brake``).
        commanded: ``(2,)`` the velocity commanded last step, where the robot has inertia
            (``relaxation_time > 0``: the velocity change goes to it); None: ``velocity``.
    """

    features: np.ndarray
    context: int
    position: np.ndarray
    velocity: np.ndarray
    neighbours: np.ndarray
    t: float
    walls: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    commanded: np.ndarray | None = None

    @property
    def context_name(self) -> str:
        return RULES[self.context]

    def terms(self) -> dict[str, np.ndarray]:
        """``{term name: (2,)}``."""
        return {name: self.features[k] for k, name in enumerate(TERMS)}


class RobotModel(Protocol):
    """A rule model's per-robot maths: from a percept to the velocity change (before the limit).

    The paper's is :class:`PaperRobotModel`. A :class:`flock_envs.models.RuleModel` supplies its
    own through a method ``robot_model(vector) -> RobotModel``; any object with this
    ``velocity_change`` can also be passed to :class:`RobotController` as ``robot_model=``.
    """

    def velocity_change(self, percept: RobotPercept, config: SimConfig) -> np.ndarray: ...


class PaperRobotModel:
    """The paper's model (``"gflock"``) for one robot: 20 weights, five per context rule; ``dv = dt * gain * sum_k w_k f_k``.

    Args:
        weights: one 20-vector in ``[0, 1]`` (rule-major, ``params.WEIGHT_NAMES`` order).
    """

    def __init__(self, weights: Any):
        w = validate_weights(weights)
        if w.shape[0] != 1:
            raise ValueError(f"PaperRobotModel takes one 20-vector, got {w.shape[0]} rows")
        self.weights = w[0].copy()
        self.weights.setflags(write=False)
        self.table = self.weights.reshape(N_RULES, N_TERMS)

    def velocity_change(self, percept: RobotPercept, config: SimConfig) -> np.ndarray:
        """``(2,)`` the rule's weighted sum of the percept's rule vectors, times ``dt * gain``.

        The sum runs term by term in the order of ``dynamics.combine`` (same rounding).
        """
        w = self.table[percept.context]
        f = percept.features
        total = w[0] * f[0]
        for k in range(1, N_TERMS):
            total = total + w[k] * f[k]
        return (config.dt * config.gain) * total


#: Translation of a moving obstacle at time t: the simulator's own function, run as plain Python
#: (its ``py_func``: no compiled code on the robot).
_motion_offset = motion_offset.py_func


class _Edges:
    """A set of polygon edges, with what the per-robot queries need precomputed."""

    def __init__(self, a: np.ndarray, b: np.ndarray, normal: np.ndarray, start: np.ndarray):
        self.a = np.ascontiguousarray(a, dtype=np.float64).reshape(-1, 2)
        self.b = np.ascontiguousarray(b, dtype=np.float64).reshape(-1, 2)
        self.ab = self.b - self.a
        self.denom = self.ab[:, 0] * self.ab[:, 0] + self.ab[:, 1] * self.ab[:, 1]
        self.safe = np.where(self.denom > 0.0, self.denom, 1.0)
        self.normal = np.ascontiguousarray(normal, dtype=np.float64).reshape(-1, 2)
        start = np.asarray(start, dtype=np.int64)  # (P + 1,): polygon p's edges are start[p]:start[p+1]
        self.poly = np.repeat(np.arange(len(start) - 1), np.diff(start))
        self._groups()

    def _groups(self) -> None:
        # where each polygon's run of edges begins (the edges come grouped by polygon)
        self.first = np.flatnonzero(np.r_[True, self.poly[1:] != self.poly[:-1]]) if len(self.poly) \
            else np.zeros(0, dtype=np.int64)

    def subset(self, idx: np.ndarray) -> "_Edges":
        """The edges ``idx`` (ascending) alone, with their polygons."""
        out = object.__new__(_Edges)
        for name in ("a", "b", "ab", "denom", "safe", "normal", "poly"):
            setattr(out, name, getattr(self, name)[idx])
        out._groups()
        return out

    def nearest(self, px: float, py: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(S,)`` offsets ``ex, ey`` from each edge's nearest point to p, and their squares' sum."""
        t = ((px - self.a[:, 0]) * self.ab[:, 0] + (py - self.a[:, 1]) * self.ab[:, 1]) / self.safe
        t = np.where(self.denom > 0.0, np.clip(t, 0.0, 1.0), 0.0)
        ex = px - (self.a[:, 0] + t * self.ab[:, 0])
        ey = py - (self.a[:, 1] + t * self.ab[:, 1])
        return ex, ey, ex * ex + ey * ey

    def crossed(self, px: float, py: float, qx: float, qy: float) -> bool:
        """Whether the segment p -> q crosses or touches an edge (twin of ``sensing._line_blocked``)."""
        if len(self.a) == 0:
            return False
        dx = qx - px
        dy = qy - py
        fx = self.ab[:, 0]
        fy = self.ab[:, 1]
        den = dx * fy - dy * fx
        wx = self.a[:, 0] - px
        wy = self.a[:, 1] - py
        par = den == 0.0  # parallel: a grazing edge is seen by the obstacle term anyway
        safe = np.where(par, 1.0, den)
        t = (wx * fy - wy * fx) / safe
        u = (wx * dy - wy * dx) / safe
        return bool((~par & (t >= 0.0) & (t <= 1.0) & (u >= 0.0) & (u <= 1.0)).any())


class _Mover:
    """A moving obstacle in its own frame: edges, bounding box and motion."""

    def __init__(self, obstacle):
        shape = np.asarray(obstacle.shape, dtype=np.float64)
        b = np.roll(shape, -1, axis=0)
        edge = b - shape
        length = np.linalg.norm(edge, axis=1, keepdims=True)
        normal = np.where(length > 0, np.stack([edge[:, 1], -edge[:, 0]], axis=1) / np.where(length > 0, length, 1),
                          0.0)
        self.edges = _Edges(shape, b, normal, [0, len(shape)])
        self.bbox = (shape[:, 0].min(), shape[:, 1].min(), shape[:, 0].max(), shape[:, 1].max())
        self.kind = obstacle.motion_index
        self.par = np.asarray(obstacle.params, dtype=np.float64)


def _vector(value: Any, name: str) -> np.ndarray:
    arr = as_real_array(value, name=name)
    if arr.shape != (2,):
        raise ValueError(f"{name} must have shape (2,) [x, y], got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} is {arr.tolist()} (must be finite)")
    return arr


def _neighbours(value: Any) -> np.ndarray:
    if value is None:
        return np.zeros((0, 4))
    arr = as_real_array(value, name="neighbours")
    if arr.size == 0:
        return np.zeros((0, 4))
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"neighbours must have shape (k, 4) [x, y, vx, vy], got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        j, c = (int(x) for x in np.argwhere(bad)[0])
        raise ValueError(f"neighbours[{j}] {('x', 'y', 'vx', 'vy')[c]} is {float(arr[j, c])} (must be finite)")
    return arr


def _time(value: Any, name: str = "t") -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(float(value)):
        raise ValueError(f"{name} must be a finite number of seconds, got {value!r}")
    return float(value)


def _wreck_on_line(wrecks: np.ndarray, px: float, py: float, qx: float, qy: float, radius: float) -> bool:
    """Whether a wreck lies closer than ``radius`` to the segment p -> q (twin of ``sensing._near_segment``)."""
    dx, dy = qx - px, qy - py
    den = dx * dx + dy * dy
    t = ((wrecks[:, 0] - px) * dx + (wrecks[:, 1] - py) * dy) / den if den > 0.0 else np.zeros(len(wrecks))
    t = np.clip(t, 0.0, 1.0)
    ex = wrecks[:, 0] - (px + t * dx)
    ey = wrecks[:, 1] - (py + t * dy)
    return bool((ex * ex + ey * ey < radius * radius).any())


def speed_limited(v: np.ndarray, v_max: float) -> np.ndarray:
    """``v`` scaled down to speed ``v_max`` if faster (the action layer's speed limit)."""
    vx, vy = float(v[0]), float(v[1])
    sp = math.sqrt(vx * vx + vy * vy)
    if sp > v_max:
        vx *= v_max / sp
        vy *= v_max / sp
    return np.array([vx, vy])


def acceleration_limited(dv: np.ndarray, dv_max: float) -> np.ndarray:
    """``dv`` scaled down to length ``dv_max = a_max * dt`` if longer: the action layer's own limit
    (``decision.dv_limited``), run as plain Python."""
    return np.array(dv_limited.py_func(float(dv[0]), float(dv[1]), dv_max))


def robot_model_of(rules: RuleSet) -> RobotModel:
    """The per-robot maths of a rule set: the paper's, or what its model's ``robot_model(vector)`` gives.

    Raises:
        ValueError: a rule model without per-robot maths, named.
    """
    if rules.model.is_paper:
        return PaperRobotModel(rules.weights)
    make = getattr(rules.model, "robot_model", None)
    if make is None:
        raise ValueError(f"rule model {rules.model.name!r} has no per-robot maths for RobotController yet "
                         f"(it needs a method robot_model(vector)); the paper's model 'gflock' has")
    return make(rules.vector)


class RobotController:
    """The rule model for one robot: sensing, decision and the acceleration limit of :mod:`flock_envs.dynamics`.

    Args:
        rules: ``"bream"``, ``"brian"`` (the shipped rules for ``n_agents``), a shipped name
            (``"brian-robust"``, ``"brian-guard3"``, ...: ``rulesets.SHIPPED_NAMES``), a rules-file path,
            a :class:`~flock_envs.rulesets.RuleSet` or a vector of ``model`` (see
            :func:`flock_envs.rulesets.ruleset`); a rules file's controller settings apply, the
            ``sim_fields`` override them.
        scenario: the map the robot flies: a registered name, a :class:`~flock_envs.Scenario`,
            or a builder (resolved for ``n_agents`` robots and ``layout_seed``); the robot
            knows its static and moving obstacles and the target, as the simulator's robots do.
        platform: a platform name (``flock_envs.platforms.PLATFORMS``: its SimConfig values
            first; the rule set's settings and ``sim_fields`` override them), or None.
        model: the rule model of a plain vector (default the paper's ``"gflock"``).
        robot_model: per-robot maths to use instead of the rule set's (an object with
            ``velocity_change(percept, config) -> (2,)``, see :class:`RobotModel`).
        n_agents: the swarm size, for ``"brian"`` and for scenarios whose layout depends on it.
        layout_seed: the layout seed of a scenario family (``"random"``).
        robot_id: this robot's id: breaks the tie of a neighbour at exactly its own position
            (the simulator pushes the lower index along +x). Default: treated as lower.
        max_age: the stateful variant forgets messages older than this (s); default
            ``comm_delay`` (rounded to steps) plus half a step: in the simulator a robot
            perceives exactly the neighbours that broadcast ``comm_delay`` ago.
        **sim_fields: any :class:`~flock_envs.SimConfig` field (ranges, ``dt``, ``gain``,
            ``a_max``, ``blocked_lookahead``, ``delay_compensation``, ``sense_period``, ...).

    Example:
        >>> ctl = RobotController("bream", scenario="tunnel")
        >>> dv = ctl.command([0.0, 0.0], [1.0, 0.0], [[1.5, 0.0, 1.0, 0.0]])
    """

    def __init__(self, rules: Any, scenario: ScenarioSpec = "tunnel", platform: str | None = None, *,
                 n_agents: int = 20, layout_seed: int = 0, robot_id: int | None = None,
                 max_age: float | None = None, model: Any = None, robot_model: RobotModel | None = None,
                 **sim_fields: Any):
        self.rules = ruleset(rules, n_agents, model=model)
        self.config = SimConfig.from_kwargs(platform=platform, **self.rules.fields(**sim_fields))
        self.platform = platform
        self.label = self.rules.name or "custom"
        self.model = robot_model_of(self.rules) if robot_model is None else robot_model
        if not callable(getattr(self.model, "velocity_change", None)):
            raise TypeError(f"robot_model must have a method velocity_change(percept, config), got "
                            f"{type(self.model).__name__}")
        if isinstance(scenario, Scenario):
            self.scenario = scenario
        else:
            self.scenario = resolve_scenario(scenario, n_agents, self.config, layout_rng(layout_seed))
        self.robot_id = robot_id
        seg = self.scenario.segments
        self._static = _Edges(seg.a, seg.b, seg.normal, seg.start)
        self._movers = tuple(_Mover(m) for m in self.scenario.moving)
        self._grid = self.scenario.edge_grid(self.config.r_obstacle)  # numpy data: which edges are near a cell
        self._cells: dict[int, Any] = {}
        self._target = np.asarray(self.scenario.target, dtype=np.float64)
        c = self.config
        # the way around the obstacles, for f5 along it (route_lookahead > 0)
        self._route = self.scenario.route_of(c.route_key)
        self._dv_max = c.a_max * c.dt
        # inertia as the simulator tells it (realism.RealParams.relax < 1): a response faster
        # than about dt / 37 reaches its command within one step and counts as none
        self._inertia = c.relaxation_time > 0 and -math.expm1(-c.dt / c.relaxation_time) < 1.0
        self.max_age = (c.comm_delay_steps * c.dt + 0.5 * c.dt) if max_age is None else _time(max_age, "max_age")
        # late_own_velocity (flock_envs 0.1's braking rule sets): the model reads the robot's own
        # velocity from its own broadcast, received back as late as its neighbours' (receive)
        self._late_own = c.late_own_velocity == 1.0 and c.comm_delay_steps > 0
        self.reset()

    # ------------------------------------------------------------------ stateless
    def sense(self, position: Any, velocity: Any, neighbours: Any = None, t: float = 0.0, *,
              neighbour_ids: Any = None, commanded: Any = None) -> RobotPercept:
        """The rule vectors and context of a robot at ``position`` moving at ``velocity`` (time ``t``).

        Args:
            position, velocity: ``(2,)`` the robot's own fix (m, m/s).
            neighbours: ``(k, 4)`` ``[x, y, vx, vy]`` of the robots whose messages it received
                (any distance: its ranges R0..R2 are applied here); None or empty: none.
            t: the time (s): where the moving obstacles are.
            neighbour_ids: ``(k,)`` their ids, only to break the tie of a neighbour at
                exactly this robot's position (see ``robot_id``).
            commanded: ``(2,)`` the last command, with inertia (``relaxation_time > 0``); it
                becomes :attr:`RobotPercept.commanded` (``gflock-guard`` guards it).
        """
        p = _vector(position, "position")
        v = _vector(velocity, "velocity")
        nb = _neighbours(neighbours)
        t = _time(t)
        c = self.config
        px, py = float(p[0]), float(p[1])
        features = np.zeros((N_TERMS, 2))
        # --- neighbours: repulsion, alignment, attraction (disjoint rings)
        dx = nb[:, 0] - px
        dy = nb[:, 1] - py
        rsq = dx * dx + dy * dy
        r0, r1, r2 = c.r_repulsion, c.r_alignment, c.r_attraction
        rep = rsq < r0 * r0
        ali = (rsq >= r0 * r0) & (rsq < r1 * r1)
        att = (rsq >= r1 * r1) & (rsq < r2 * r2)
        inv = 1.0 / np.sqrt(np.maximum(rsq, 1e-300))  # finite for a coincident neighbour
        s_rep = np.where(rep, r0 * inv - 1.0, 0.0)  # (R0 - r) / r
        s_att = np.where(att, r2 * inv - 1.0, 0.0)
        features[REPULSION] = (-(s_rep * dx).sum(), -(s_rep * dy).sum())
        same = rep & (rsq == 0.0)
        if same.any():  # coincident: pushed apart along x by id order (the simulator's rule)
            ids = np.full(len(nb), np.inf) if neighbour_ids is None else np.asarray(neighbour_ids, dtype=float)
            own = -np.inf if self.robot_id is None else self.robot_id
            features[REPULSION, 0] += (np.where(own < ids, r0, -r0) * same).sum()
        features[ATTRACTION] = ((s_att * dx).sum(), (s_att * dy).sum())
        n_ali = int(ali.sum())
        if n_ali:
            vn = nb[ali, 2:4]
            sp = np.sqrt(vn[:, 0] * vn[:, 0] + vn[:, 1] * vn[:, 1])
            moving = sp > c.heading_min_speed  # a neighbour without a heading counts, adds nothing
            head = np.where(moving[:, None], vn / np.where(moving, sp, 1.0)[:, None], 0.0)
            features[ALIGNMENT] = head.sum(axis=0) / n_ali
        # --- obstacles: nearest boundary point per polygon within R3; the edge directions
        r3 = c.r_obstacle
        r3sq = r3 * r3
        ob = np.zeros(2)
        sums = np.zeros(2)
        n_near = 0
        near_any = False
        walls = []
        for edges, qx, qy in self._obstacle_frames(px, py, t, r3):
            ex, ey, dsq = edges.nearest(qx, qy)
            close = dsq < r3sq
            if close.any():
                n_near += int(close.sum())
                d = np.sqrt(dsq[close])
                on = d == 0.0  # exactly on an edge: its outward normal is the direction
                dirs = np.where(on[:, None], edges.normal[close],
                                np.stack([ex[close], ey[close]], axis=1) / np.where(on, 1.0, d)[:, None])
                sums += dirs.sum(axis=0)
                # per polygon, its nearest edge (the first of equals, as the kernel's strict <)
                order = np.lexsort((dsq, edges.poly))
                for s_ in order[edges.first]:
                    if dsq[s_] < r3sq:
                        near_any = True
                        walls.append((ex[s_], ey[s_], edges.normal[s_, 0], edges.normal[s_, 1]))
                        if dsq[s_] > 0.0:
                            dd = math.sqrt(dsq[s_])
                            g = (r3 - dd) / dd
                            ob += (g * ex[s_], g * ey[s_])
                        else:
                            ob += r3 * edges.normal[s_]
        # failed robots it knows of (set_wrecks): point obstacles, as the sensing kernel's
        wrecks = self.wrecks
        if len(wrecks):
            for wx_, wy_ in wrecks:
                ex_ = px - wx_
                ey_ = py - wy_
                dsq_ = ex_ * ex_ + ey_ * ey_
                if dsq_ < r3sq:
                    n_near += 1
                    near_any = True
                    walls.append((ex_, ey_, 1.0, 0.0))  # a point: the kernel's braking and guard use it too
                    if dsq_ > 0.0:
                        dd = math.sqrt(dsq_)
                        sums += (ex_ / dd, ey_ / dd)
                        g = (r3 - dd) / dd
                        ob += (g * ex_, g * ey_)
        features[OBSTACLE_AVOIDANCE] = ob
        # --- target
        tx = float(self._target[0]) - px
        ty = float(self._target[1]) - py
        rt = math.sqrt(tx * tx + ty * ty)
        wx, wy = self._route.waypoint(px, py) if self._route is not None else (math.nan, math.nan)
        dwx = wx - px
        dwy = wy - py
        dw = math.sqrt(dwx * dwx + dwy * dwy)
        if dw > 0.0:  # along the way around (False for NaN: no waypoint)
            tx = dwx / dw
            ty = dwy / dw
        elif rt > 0.0:
            tx /= rt
            ty /= rt
        else:
            tx = ty = 0.0
        features[TARGET] = (tx, ty)
        # --- context, in precedence order: near_target, confined, obstacle_side, free_flight
        near_target = rt < c.r_near_target
        confined = n_near >= 2 and math.sqrt(sums[0] * sums[0] + sums[1] * sums[1]) <= c.confined_cos_half * n_near
        if near_target:
            context = NEAR_TARGET
        elif confined:
            context = CONFINED
        else:
            if c.blocked_lookahead > 0.0:
                reach = min(c.blocked_lookahead, rt)
                blocked = self.sight_blocked(px, py, px + reach * tx, py + reach * ty, t)
                if not blocked and len(wrecks):  # a failed robot in the way blocks the line too
                    blocked = _wreck_on_line(wrecks, px, py, px + reach * tx, py + reach * ty,
                                             c.collision_distance)
            else:
                blocked = near_any
            context = OBSTACLE_SIDE if blocked else FREE_FLIGHT
        return RobotPercept(features=features, context=context, position=p, velocity=v,
                            neighbours=nb[rsq < r2 * r2], t=t, walls=np.array(walls, dtype=np.float64).reshape(-1, 4),
                            commanded=None if commanded is None else _vector(commanded, "commanded"))

    def _static_near(self, px: float, py: float) -> "_Edges | None":
        """The static edges the scenario's edge grid lists for the robot's cell (every edge
        within R3 is listed; outside the grid none is within R3), cached per cell."""
        g = self._grid
        fx = (px - g.origin[0]) / g.cell
        fy = (py - g.origin[1]) / g.cell
        if not (fx >= 0.0 and fy >= 0.0 and fx < g.nx and fy < g.ny):
            return None
        c = int(fx) * g.ny + int(fy)
        hit = self._cells.get(c)
        if hit is None:
            idx = g.edges[g.start[c]:g.start[c + 1]]
            hit = self._cells[c] = self._static.subset(idx) if len(idx) else False
        return hit or None

    def _obstacle_frames(self, px: float, py: float, t: float, reach: float):
        """The edge sets within reach and the robot's position in each one's frame."""
        near = self._static_near(px, py)
        if near is not None:
            yield near, px, py
        for m in self._movers:
            ox, oy = _motion_offset(m.kind, m.par, t)
            lx, ly = px - ox, py - oy
            x0, y0, x1, y1 = m.bbox
            if x0 - reach <= lx <= x1 + reach and y0 - reach <= ly <= y1 + reach:
                yield m.edges, lx, ly

    def sight_blocked(self, px: float, py: float, qx: float, qy: float, t: float = 0.0) -> bool:
        """Whether a static or moving obstacle edge (where it is at ``t``) crosses the segment p -> q."""
        if self._static.crossed(px, py, qx, qy):
            return True
        for m in self._movers:
            ox, oy = _motion_offset(m.kind, m.par, t)
            if m.edges.crossed(px - ox, py - oy, qx - ox, qy - oy):
                return True
        return False

    def rule_dv(self, percept: RobotPercept) -> np.ndarray:
        """``(2,)`` the model's velocity change for ``percept``, before the acceleration limit."""
        dv = np.asarray(self.model.velocity_change(percept, self.config), dtype=np.float64)
        if dv.shape != (2,) or not np.isfinite(dv).all():
            raise ValueError(f"model {self.label} returned velocity change {dv!r} (must be 2 finite numbers)")
        return dv

    def command(self, position: Any, velocity: Any, neighbours: Any = None, t: float = 0.0, *,
                neighbour_ids: Any = None, commanded: Any = None) -> np.ndarray:
        """``(2,)`` the velocity change (m/s) the simulator would apply: the rule's, limited to ``a_max * dt``.

        Args: as :meth:`sense`.
        """
        inertia = commanded is not None and self._inertia
        percept = self.sense(position, velocity, neighbours, t, neighbour_ids=neighbour_ids,
                             commanded=commanded if inertia else None)
        return acceleration_limited(self.rule_dv(percept), self._dv_max)

    def next_velocity(self, position: Any, velocity: Any, neighbours: Any = None, t: float = 0.0, *,
                      commanded: Any = None) -> np.ndarray:
        """``(2,)`` the velocity to command next: ``(commanded or velocity) + dv``, speed-limited to ``v_max``.

        ``commanded``: the previous command, with inertia (``relaxation_time > 0``: the
        simulator adds dv to the command, which the velocity follows); default ``velocity``.
        """
        dv = self.command(position, velocity, neighbours, t, commanded=commanded)
        base = _vector(velocity if commanded is None else commanded, "commanded")
        return speed_limited(base + dv, self.config.v_max)

    def set_wrecks(self, points: Any) -> None:
        """The failed robots this robot knows of: ``(m, 2)`` positions (m), point obstacles from now on.

        As the simulator's robots sense failed robots (realism option ``failure_rate``): each
        within ``r_obstacle`` adds to the obstacle term and counts towards 'confined', and one
        within ``collision_distance`` of the line of sight blocks it. None or empty: none.
        """
        if points is None or np.size(points) == 0:
            self.wrecks = np.zeros((0, 2))
            return
        arr = as_real_array(points, name="wrecks")
        if arr.ndim != 2 or arr.shape[1] != 2 or not np.isfinite(arr).all():
            raise ValueError(f"wrecks must be a finite (m, 2) array of positions, got shape {arr.shape}")
        self.wrecks = arr.copy()

    # ------------------------------------------------------------------ stateful
    def reset(self) -> None:
        """Forget every message, the held perception and the known wrecks (a new episode)."""
        self.wrecks = np.zeros((0, 2))
        self._inbox: dict[Any, tuple[np.ndarray, float]] = {}
        self._own_echo: tuple[np.ndarray, float] | None = None  # its own broadcast, received back
        self._held: np.ndarray | None = None
        self._next_refresh = -math.inf
        self.commanded: np.ndarray | None = None
        self.last_percept: RobotPercept | None = None

    def receive(self, robot_id: Any, message: Any, stamp: float) -> None:
        """Take in a neighbour's message ``[x, y, vx, vy]`` fixed at time ``stamp`` (s); the newest per robot is kept.

        The robot's own broadcast (``robot_id`` its own) is dropped, but with ``late_own_velocity``
        = 1 and a ``comm_delay``, where its velocity is what the model reads as the robot's own.
        """
        own = robot_id == self.robot_id and robot_id is not None
        if own and not self._late_own:
            return
        msg = as_real_array(message, name=f"message from robot {robot_id!r}")
        if msg.shape not in ((4,), (1, 4)):
            raise ValueError(f"message from robot {robot_id!r} must be [x, y, vx, vy], got shape {msg.shape}")
        msg = _neighbours(msg.reshape(1, 4))
        stamp = _time(stamp, f"stamp of the message from robot {robot_id!r}")
        old = self._own_echo if own else self._inbox.get(robot_id)
        if old is None or stamp >= old[1]:
            if own:
                self._own_echo = (msg[0], stamp)
            else:
                self._inbox[robot_id] = (msg[0], stamp)

    def forget(self, robot_id: Any) -> None:
        """Drop robot ``robot_id``'s message (e.g. it said it arrived)."""
        self._inbox.pop(robot_id, None)

    def perceived(self, t: float) -> tuple[np.ndarray, list]:
        """``(k, 4)`` the neighbours as perceived at ``t`` from the messages, and their ids.

        Messages older than ``max_age`` are dropped; the others are moved on by
        ``delay_compensation`` times their velocity times their age (dead reckoning).
        """
        t = _time(t)
        comp = self.config.delay_compensation
        rows, ids = [], []
        for rid in list(self._inbox):
            msg, stamp = self._inbox[rid]
            age = t - stamp
            if age > self.max_age + 1e-9:
                del self._inbox[rid]
                continue
            age = max(age, 0.0)
            rows.append([msg[0] + comp * age * msg[2], msg[1] + comp * age * msg[3], msg[2], msg[3]])
            ids.append(rid)
        return (np.array(rows, dtype=np.float64).reshape(-1, 4), ids)

    def step(self, position: Any, velocity: Any, t: float) -> np.ndarray:
        """The stateful control step at time ``t``: ``(2,)`` the limited velocity change.

        At a refresh (every ``sense_period``, at least every call when it is 0) the robot
        senses from its messages (:meth:`perceived`) and its own fix; in between it holds
        that percept, as the simulator holds its perception (and that decision, but for a model
        that reads the moving command under inertia, such as ``gflock-guard``). The command it keeps
        (:attr:`commanded`, speed-limited ``commanded + dv`` with inertia, else ``velocity + dv``)
        is what a velocity loop should track.
        """
        t = _time(t)
        v = _vector(velocity, "velocity")
        if self._held is None or t >= self._next_refresh - 1e-9:
            nb, ids = self.perceived(t)
            # the velocity the model reads as its own: its fix, or (late_own_velocity) its broadcast's
            v_own = self._own_echo[0][2:4] if self._late_own and self._own_echo is not None else v
            self.last_percept = self.sense(position, v_own, nb, t, neighbour_ids=ids)
            self._held = self.rule_dv(self.last_percept)
            period = self.config.sense_period_steps * self.config.dt
            self._next_refresh = (t if self._next_refresh == -math.inf else self._next_refresh) + period
            while self._next_refresh <= t + 1e-9:
                self._next_refresh += period
        inertia = self._inertia and self.commanded is not None
        # with inertia a model may read the command (gflock-guard does), which moves while the
        # perception is held: the held percept with this step's command, as the simulator does
        held = self.rule_dv(replace(self.last_percept, commanded=self.commanded)) if inertia else self._held
        dv = acceleration_limited(held, self._dv_max)
        base = self.commanded if inertia else v
        self.commanded = speed_limited(base + dv, self.config.v_max)
        return dv
