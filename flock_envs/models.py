"""Rule models: what a parameter vector means, as objects, with one registry.

A rule model names, once, every parameter a tuner searches over (name, unit, bounds,
default) and says how a robot turns its perception into a velocity change. Three ship:

* ``"gflock"`` (the default): the paper's eq. (1), the 20 context weights and nothing else.
  Its vectors are the 20-vectors every face has always taken, flown bit for bit as before.
* ``"gflock-brake"``: eq. (1) plus three terms of Vasarhelyi et al.'s robotsim model
  (*Optimized flocking of autonomous drones in confined environments*, Science Robotics
  2018), which flew 30 drones outdoors under delay, GPS noise and inertia:

  - **velocity alignment limited by a braking curve** (their "friction"): a neighbour j at
    distance r may approach at most ``max(v_slack, D(r - r_f, a_f, p_f))``, the largest relative
    speed that can still be braked away before the gap closes; any excess is damped,
    ``dv += dt * c_f * (|v_ij| - allowed) * (-v_ij / |v_ij|)``, summed over the neighbours
    within R2. It reacts to a closing speed long before the repulsion zone is reached, so a
    robot that perceives late still brakes in time;
  - **braking before walls** through a virtual "shill" agent at the nearest point of every
    obstacle within R3, moving away from the wall at ``v_s``: the robot's velocity relative to
    it is limited by ``D(d - r_s, a_s, p_s)`` the same way (gain ``c_s``);
  - **a speed cap per context rule**: a robot faster than ``cap_k * v_max`` in context k
    brakes towards it (e.g. slower in the confined tunnel).

  ``D(r, a, p)`` is robotsim's braking curve: 0 for r <= 0, ``r p`` while ``r p < a / p``,
  else ``sqrt(2 a r - a^2 / p^2)``. With every gain 0 and every cap 1 the model is the paper's,
  bit for bit (tested).
* ``"gflock-guard"``: ``gflock-brake`` plus a hard guard of the new velocity (the command, with
  inertia) after the acceleration limit. Against every neighbour within ``guard.neighbour_range``
  the approach speed relative to its velocity is cut to ``D(r - guard.neighbour_offset, a_n, p)``;
  then against every obstacle within R3 (static, moving, failed robots) the approach speed to
  its nearest point is cut to ``D(d - guard.wall_offset, a_w, p)``. The cuts are summed, and the
  change kept within ``a_max * dt`` with the largest wall cut's component first. With the
  controller setting ``crowd_brake`` > 0, a robot whose neighbour cuts cancel (neighbours closing
  in from different sides, where two streams merge) first caps its new speed at
  ``v_max * max(crowd_floor, 1 - crowd_brake * c)``, c = the cuts' sizes minus their sum's. With
  ``guard_delay_margin`` = k > 0, each neighbour's approach speed counts ``k * a_max * age`` more,
  age = latency + comm_delay (whole steps) up to ``guard_delay_horizon``: what the neighbour may
  have changed since the message the robot perceives it by. The soft
  braking terms can be outweighed by the rest of eq. (1) (attraction, the target, a crowd's
  repulsion pushing a robot at a wall); the guard cannot: with exact perception a robot never
  closes on a wall faster than it can brake.

A model's vector is its 20 weights (``params.WEIGHTS`` order) followed by its own
parameters (:attr:`RuleModel.extra`). Every face takes ``model=`` (a name or object); a rules
file names its model. A user's model subclasses :class:`RuleModel`, implements
:meth:`RuleModel.velocity_change`, and is registered with :func:`register_rule_model`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from .decision import (CAP_FIRST, CROWD_TOLERANCE, F_ACCEL, F_GAIN, F_OFFSET, F_SLACK, F_SLOPE,  # noqa: F401
                       G_NB_ACCEL, G_NB_OFFSET, G_NB_RANGE, G_SLOPE, G_WALL_ACCEL, G_WALL_OFFSET, GUARD_FIRST,
                       S_ACCEL, S_GAIN, S_OFFSET, S_SLOPE, S_SPEED, _excess, _shill, braking_curve)
from .geometry import seg_nearest
from .params import (N_RULES, N_TERMS, N_WEIGHTS, RULES, WEIGHT_HIGH, WEIGHT_LOW, WEIGHT_NAMES, _short, as_real_array,
                     validate_weights)


@dataclass(frozen=True)
class ModelParam:
    """One parameter of a rule model beyond the 20 weights (declared once: unit, bounds, default)."""

    name: str
    unit: str
    low: float
    high: float
    default: float
    doc: str


class RuleModel:
    """A rule model: the 20 weights of eq. (1) plus the parameters in :attr:`extra`.

    Attributes:
        name: the registry key, recorded in rules files.
        extra: the model's own parameters, after the 20 weights in every vector.
        doc: one line on what it adds.
        unnamed_settings: the controller settings a rules file of this model that does not name
            them was tuned with: settings added later whose default flies the model differently.
    """

    name: str = ""
    extra: tuple[ModelParam, ...] = ()
    doc: str = ""
    unnamed_settings: Mapping[str, float] = MappingProxyType({})

    @property
    def dim(self) -> int:
        """Length of a parameter vector: 20 + ``len(extra)``."""
        return N_WEIGHTS + len(self.extra)

    @property
    def names(self) -> tuple[str, ...]:
        """Every parameter name, in vector order."""
        return WEIGHT_NAMES + tuple(p.name for p in self.extra)

    @property
    def low(self) -> np.ndarray:
        return np.concatenate([WEIGHT_LOW, [p.low for p in self.extra]])

    @property
    def high(self) -> np.ndarray:
        return np.concatenate([WEIGHT_HIGH, [p.high for p in self.extra]])

    def bounds(self) -> list[tuple[float, float]]:
        """``[(low, high)] * dim`` in vector order, for optimizers that want bounds as data."""
        return list(zip(self.low.tolist(), self.high.tolist()))

    def defaults(self) -> np.ndarray:
        """The ``(len(extra),)`` defaults of the model's own parameters."""
        return np.array([p.default for p in self.extra], dtype=np.float64)

    def embed(self, weights: Any) -> np.ndarray:
        """20-vectors ``(P, 20)`` (or one) extended by the defaults: ``(P, dim)``."""
        w = np.atleast_2d(as_real_array(weights, name="weights"))
        return np.hstack([w, np.tile(self.defaults(), (w.shape[0], 1))])

    def validate(self, vectors: Any, *, name: str = "weights") -> np.ndarray:
        """``vectors`` as a float64 ``(P, dim)`` array, or an error naming the row, parameter and value.

        Raises:
            TypeError: not real numbers.
            ValueError: wrong shape, NaN/inf, or outside a parameter's bounds.
        """
        arr = as_real_array(vectors, name=name)
        if arr.ndim == 1:
            arr = arr[None, :]
        if arr.ndim != 2 or arr.shape[1] != self.dim or arr.shape[0] < 1:
            raise ValueError(f"{name} of rule model {self.name!r} must have shape ({self.dim},) or "
                             f"(P, {self.dim}) with P >= 1, got shape {np.shape(vectors)}")
        bad = ~np.isfinite(arr)
        if bad.any():
            p, k = np.argwhere(bad)[0]
            raise ValueError(f"{name}[{p}] {self.names[k]} is {float(arr[p, k])} (must be finite)")
        out = (arr < self.low) | (arr > self.high)
        if out.any():
            p, k = np.argwhere(out)[0]
            raise ValueError(f"{name}[{p}] {self.names[k]} = {float(arr[p, k])!r} is outside "
                             f"[{self.low[k]:g}, {self.high[k]:g}]")
        return np.ascontiguousarray(arr)

    def split(self, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Validated ``(P, dim)`` -> the ``(P, 20)`` weights and the ``(P, len(extra))`` own parameters."""
        arr = self.validate(vectors)
        return np.ascontiguousarray(arr[:, :N_WEIGHTS]), np.ascontiguousarray(arr[:, N_WEIGHTS:])

    def params_to_dict(self, vector: Any) -> dict[str, float]:
        """``{name: value}`` of one vector's own parameters (the rules file's ``params``)."""
        _, extra = self.split(vector)
        return {p.name: float(v) for p, v in zip(self.extra, extra[0])}

    def params_from_dict(self, params: Mapping[str, Any]) -> np.ndarray:
        """Inverse of :meth:`params_to_dict`; names every missing or unknown key."""
        if not isinstance(params, Mapping):
            raise ValueError(f"params of rule model {self.name!r} must be an object {{name: value}}, "
                             f"got {type(params).__name__}")
        names = [p.name for p in self.extra]
        unknown = sorted(set(params) - set(names))
        missing = sorted(set(names) - set(params))
        if unknown or missing:
            raise ValueError(f"params of rule model {self.name!r}: unknown {unknown}, missing {missing}")
        out = np.empty(len(names))
        for k, key in enumerate(names):
            value = params[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"params[{key!r}] must be a number, got {_short(value)}")
            out[k] = float(value)
        return out

    @property
    def is_paper(self) -> bool:
        """Whether the compiled eq. (1) loop flies it: 20 weights, no :meth:`velocity_change` of its own."""
        return not self.extra and type(self).velocity_change is RuleModel.velocity_change

    def velocity_change(self, sim: Any, sensing: Any, weights: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """The ``(B, N, 2)`` velocity change of every robot at the simulator's current step.

        Args:
            sim: the :class:`~flock_envs.dynamics.Simulator` (its ``perceived()`` state, layout
                arrays, config and sorted rows are what a model may read).
            sensing: this step's :class:`~flock_envs.sensing.Sensing` (rule vectors, contexts).
            weights: ``(B, 20)``; extra: ``(B, len(extra))`` the model's own parameters.
        """
        raise NotImplementedError(f"rule model {self.name!r} has own parameters but no velocity_change")

    def __repr__(self) -> str:
        return f"<RuleModel {self.name!r}: {self.dim} parameters>"


class PaperModel(RuleModel):
    """Eq. (1) of the paper: 20 context weights, nothing else (flown by the compiled loop)."""

    name = "gflock"
    doc = "the paper's eq. (1): four context rules x five terms"

    def validate(self, vectors: Any, *, name: str = "weights") -> np.ndarray:
        return validate_weights(vectors, name=name)


# --- the braking model ---------------------------------------------------------------------

class BrakeModel(RuleModel):
    """Eq. (1) plus robotsim's braking-curve alignment, wall braking and a speed cap per context."""

    name = "gflock-brake"
    finite_by_construction = True  # every term is bounded: the simulator need not check it
    compiled = True  # the simulator's compiled loop flies its terms (Simulator.run(weights, extra))
    doc = "eq. (1) + braking-curve alignment, shill-agent wall braking, a speed cap per context"
    # flock_envs 0.1's kernel read the robot's own velocity from the late messages (comm_delay)
    unnamed_settings = MappingProxyType({"late_own_velocity": 1.0})
    extra = (
        ModelParam("friction.gain", "1/s", 0.0, 5.0, 0.0,
                   "c_f: share of the excess relative speed damped per second"),
        ModelParam("friction.offset", "m", 0.0, 8.0, 1.0,
                   "r_f: distance at which no relative speed is allowed any more"),
        ModelParam("friction.accel", "m/s^2", 0.05, 8.0, 2.0, "a_f: deceleration of the braking curve"),
        ModelParam("friction.slope", "1/s", 0.05, 10.0, 1.0, "p_f: slope of the curve's linear part"),
        ModelParam("friction.slack", "m/s", 0.0, 4.0, 0.5, "v_slack: relative speed always allowed"),
        ModelParam("wall.gain", "1/s", 0.0, 5.0, 0.0, "c_s: share of the excess speed towards a wall damped per second"),
        ModelParam("wall.offset", "m", 0.0, 4.0, 0.5, "r_s: distance from the wall where the shill stands"),
        ModelParam("wall.accel", "m/s^2", 0.05, 8.0, 2.0, "a_s: deceleration of the wall's braking curve"),
        ModelParam("wall.slope", "1/s", 0.05, 10.0, 1.0, "p_s: slope of its linear part"),
        ModelParam("wall.speed", "m/s", 0.0, 4.0, 1.0, "v_s: speed of the shill agent, away from the wall"),
    ) + tuple(ModelParam(f"speed_cap.{rule}", "1", 0.05, 1.0, 1.0,
                         f"largest speed in context {rule}, as a share of v_max") for rule in RULES)

    def robot_model(self, vector: Any) -> "BrakeRobotModel":
        """The per-robot maths of one vector (for :class:`flock_envs.RobotController`)."""
        return BrakeRobotModel(vector)

    def velocity_change(self, sim: Any, sensing: Any, weights: np.ndarray, extra: np.ndarray) -> np.ndarray:
        dv = np.zeros((sim.state.batch_size, sim.state.n_agents, 2))  # inactive robots: 0
        sim.brake(np.ascontiguousarray(weights, dtype=np.float64), np.ascontiguousarray(extra, dtype=np.float64),
                  sensing, dv)
        return dv


class BrakeRobotModel:
    """``gflock-brake`` for ONE robot (:class:`flock_envs.RobotController`): plain numpy, no kernel.

    Args:
        vector: one ``gflock-brake`` vector (34 values).

    ``velocity_change(percept, config)`` reads the percept's rule vectors and context, its own
    velocity, its ``neighbours`` ``(k, 4)`` within R2 and its ``walls`` ``(m, 4)``: per obstacle
    within R3, the robot minus its nearest point and that edge's outward normal.
    """

    #: The rule model whose vectors it takes (a subclass names its own).
    model_name = "gflock-brake"

    def __init__(self, vector: Any):
        w, x = get_rule_model(self.model_name).split(vector)
        self.weights = w[0].reshape(N_RULES, N_TERMS)
        self.x = x[0]

    def velocity_change(self, percept: Any, config: Any) -> np.ndarray:
        x = self.x
        v = np.asarray(percept.velocity, dtype=np.float64)
        rule = self.weights[percept.context]
        f = percept.features
        base = rule[0] * f[0]
        for k in range(1, N_TERMS):
            base = base + rule[k] * f[k]
        fric = np.zeros(2)
        for nx_, ny_, nvx, nvy in np.asarray(percept.neighbours, dtype=np.float64):
            r = math.hypot(nx_ - percept.position[0], ny_ - percept.position[1])
            allowed = max(x[F_SLACK], braking_curve(r - x[F_OFFSET], x[F_ACCEL], x[F_SLOPE]))
            fric += _excess(v[0] - nvx, v[1] - nvy, allowed)
        shill = np.zeros(2)
        for ex, ey, nx_, ny_ in np.asarray(getattr(percept, "walls", np.zeros((0, 4))), dtype=np.float64):
            shill += _shill(v[0], v[1], ex, ey, math.sqrt(ex * ex + ey * ey), nx_, ny_, x)
        share = x[CAP_FIRST + percept.context]
        sp = math.hypot(v[0], v[1])
        keep = -(sp - share * config.v_max) / sp * v if share < 1.0 and sp > share * config.v_max else np.zeros(2)
        return (config.dt * config.gain) * base + config.dt * (x[F_GAIN] * fric + x[S_GAIN] * shill) + keep


# --- the guarded braking model ---------------------------------------------------------------

class GuardModel(BrakeModel):
    """``gflock-brake`` plus a hard guard: no approach faster than a braking curve, to walls or neighbours."""

    name = "gflock-guard"
    doc = "gflock-brake + a hard braking-curve guard of the new velocity against neighbours and walls"
    extra = BrakeModel.extra + (
        ModelParam("guard.wall_offset", "m", 0.0, 2.0, 0.5,
                   "distance from an obstacle at which no approach speed is allowed any more"),
        ModelParam("guard.wall_accel", "m/s^2", 0.05, 8.0, 2.0, "deceleration of the wall guard's braking curve"),
        ModelParam("guard.neighbour_offset", "m", 0.0, 2.0, 0.4,
                   "distance from a neighbour at which no approach speed is allowed any more"),
        ModelParam("guard.neighbour_accel", "m/s^2", 0.05, 8.0, 2.0,
                   "deceleration of the neighbour guard's braking curve"),
        ModelParam("guard.neighbour_range", "m", 0.0, 8.0, 2.0,
                   "neighbours closer than this are guarded (at most R2; 0: no neighbour guard)"),
        ModelParam("guard.slope", "1/s", 0.05, 10.0, 2.0, "slope of both guard curves' linear part"),
    )

    def robot_model(self, vector: Any) -> "GuardRobotModel":
        return GuardRobotModel(vector)


class GuardRobotModel(BrakeRobotModel):
    """``gflock-guard`` for ONE robot: :class:`BrakeRobotModel`'s change, then :func:`guard_reference`
    (reads the percept's ``commanded`` velocity, with inertia, as the kernel reads the command)."""

    model_name = "gflock-guard"

    def velocity_change(self, percept: Any, config: Any) -> np.ndarray:
        dv = super().velocity_change(percept, config)
        v = np.asarray(percept.velocity, dtype=np.float64)
        base = v if getattr(percept, "commanded", None) is None else np.asarray(percept.commanded, dtype=np.float64)
        nb = np.asarray(percept.neighbours, dtype=np.float64).reshape(-1, 4)
        rel = np.column_stack([percept.position[0] - nb[:, 0], percept.position[1] - nb[:, 1], nb[:, 2:]])
        walls = np.asarray(getattr(percept, "walls", np.zeros((0, 4))), dtype=np.float64).reshape(-1, 4)
        return guard_reference(dv, base, rel, walls, self.x, config)


def _curve(r: float, a: float, p: float) -> float:
    """The braking curve ``D(r, a, p)`` in plain Python, for the numpy twins (the kernel has its own)."""
    if r <= 0.0:
        return 0.0
    return r * p if r * p < a / p else math.sqrt(2.0 * a * r - a * a / (p * p))


def guard_reference(dv: np.ndarray, base: np.ndarray, neighbours: np.ndarray, walls: np.ndarray, x: np.ndarray,
                    config: Any) -> np.ndarray:
    """``gflock-guard``'s guard of one robot's velocity change, in numpy (the kernel's twin).

    Args:
        dv: ``(2,)`` ``gflock-brake``'s change; base: ``(2,)`` the velocity it goes to (the
            command, with inertia).
        neighbours: ``(k, 4)`` per neighbour within R2: the robot minus its position, its velocity.
        walls: ``(m, 4)`` per obstacle within R3: the robot minus its nearest point, the edge's normal.
        x: the model's own parameters (``GuardModel.extra`` order); config: the ``SimConfig``.

    Returns:
        ``(2,)`` the guarded change, within ``a_max * dt``.
    """
    def cut(g, u, d, offset, accel, margin=0.0):  # the excess approach speed (plus margin) along -u
        return max(0.0, -float(g @ u) - _curve(d - offset, accel, x[G_SLOPE]) + margin)

    dv_max = config.a_max * config.dt
    m = math.hypot(dv[0], dv[1])
    dd = dv * (dv_max / m) if m > dv_max else np.array(dv, dtype=np.float64)
    g = base + dd
    reach = min(x[G_NB_RANGE], config.r_attraction)
    # guard_delay_margin: room for what a neighbour may have changed since its message (a_max over its age)
    margin = config.guard_delay_speed
    total = np.zeros(2)
    sizes = 0.0  # the neighbour cuts' sizes: where they cancel, the crowd cap (crowd_brake)
    for ex, ey, nvx, nvy in neighbours:
        d = math.hypot(ex, ey)
        if 0.0 < d < reach:
            u = np.array([ex, ey]) / d
            c = cut(g - np.array([nvx, nvy]), u, d, x[G_NB_OFFSET], x[G_NB_ACCEL], margin)
            total = total + c * u
            sizes += c
    cancelled = sizes - math.hypot(total[0], total[1])
    g_n = g + total
    worst, w = 0.0, np.zeros(2)
    for ex, ey, nx_, ny_ in walls:
        d = math.hypot(ex, ey)
        u = np.array([ex, ey]) / d if d > 0.0 else np.array([nx_, ny_])
        c = cut(g_n, u, d, x[G_WALL_OFFSET], x[G_WALL_ACCEL])
        total = total + c * u
        if c > worst:
            worst, w = c, u
    dd = dd + total
    if config.crowd_brake > 0.0 and cancelled > CROWD_TOLERANCE:
        cap = config.v_max * max(config.crowd_floor, 1.0 - config.crowd_brake * cancelled)
        h = base + dd
        speed = math.hypot(h[0], h[1])
        if speed > cap:
            dd = dd - (speed - cap) / speed * h
    if math.hypot(dd[0], dd[1]) <= dv_max:
        return dd
    dn = float(dd @ w)
    if dn >= dv_max:
        return dv_max * w
    dn = max(dn, 0.0)
    t = dd - dn * w
    room = math.sqrt(dv_max * dv_max - dn * dn)
    tm = math.hypot(t[0], t[1])
    return dn * w + (room / tm if tm > room else 1.0) * t


def brake_reference(weights: np.ndarray, extra: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                    active: np.ndarray, context: np.ndarray, features: np.ndarray, seg_a: np.ndarray,
                    seg_b: np.ndarray, normals: np.ndarray, seg_poly: np.ndarray, config: Any) -> np.ndarray:
    """The numpy twin of ``gflock-brake``'s (and ``gflock-guard``'s) velocity change (ideal perception,
    static obstacles).

    Plain loops over robots and polygons (clear, slow): the tests hold the kernel to it.

    Args:
        weights: ``(B, 20)``; extra: ``(B, len(BrakeModel.extra))`` (or ``GuardModel``'s).
        pos, vel: ``(B, N, 2)``; active: ``(B, N)``; context ``(B, N)``, features ``(B, N, 5, 2)``:
            the sensing of this state.
        seg_a, seg_b: ``(S, 2)`` the ends of every static edge of the (one) layout, ``normals``
            their outward normals ``(S, 2)``, ``seg_poly`` ``(S,)`` their polygon.
        config: the ``SimConfig``.

    Returns:
        ``(B, N, 2)``, zero for inactive robots.
    """
    c = config
    B, N = active.shape
    out = np.zeros((B, N, 2))

    def excess(rel, allowed):
        s = math.hypot(rel[0], rel[1])
        return np.zeros(2) if s <= allowed else -(s - allowed) / s * rel

    for b in range(B):
        x = extra[b]
        for i in np.flatnonzero(active[b]):
            v = vel[b, i]
            fric = np.zeros(2)
            near = []  # the neighbours within R2: the robot minus their position, their velocity (the guard's)
            for j in np.flatnonzero(active[b]):
                r = math.hypot(*(pos[b, j] - pos[b, i]))
                if j != i and r < c.r_attraction:
                    allowed = max(x[F_SLACK], _curve(r - x[F_OFFSET], x[F_ACCEL], x[F_SLOPE]))
                    fric = fric + excess(v - vel[b, j], allowed)
                    near.append([*(pos[b, i] - pos[b, j]), *vel[b, j]])
            shill = np.zeros(2)
            walls = []
            for poly in np.unique(seg_poly):
                best, q_best, s_best = np.inf, None, -1
                for s in np.flatnonzero(seg_poly == poly):
                    q = np.array(seg_nearest(pos[b, i, 0], pos[b, i, 1], *seg_a[s], *seg_b[s]))
                    d2 = float(np.sum((pos[b, i] - q) ** 2))
                    if d2 < best:
                        best, q_best, s_best = d2, q, s
                if best < c.r_obstacle ** 2:
                    d = math.sqrt(best)
                    u = (pos[b, i] - q_best) / d if d > 0 else normals[s_best]
                    shill = shill + excess(v - x[S_SPEED] * u, _curve(d - x[S_OFFSET], x[S_ACCEL], x[S_SLOPE]))
                    walls.append([*(pos[b, i] - q_best), *normals[s_best]])
            rule = weights[b].reshape(N_RULES, N_TERMS)[context[b, i]]
            base = rule[0] * features[b, i, 0]
            for k in range(1, N_TERMS):
                base = base + rule[k] * features[b, i, k]
            share = x[CAP_FIRST + context[b, i]]
            cap = share * c.v_max
            sp = math.hypot(v[0], v[1])
            keep = -(sp - cap) / sp * v if share < 1.0 and sp > cap else np.zeros(2)
            out[b, i] = c.dt * c.gain * base + c.dt * (x[F_GAIN] * fric + x[S_GAIN] * shill) + keep
            if len(x) > GUARD_FIRST:  # gflock-guard
                out[b, i] = guard_reference(out[b, i], v, np.array(near).reshape(-1, 4), np.array(walls).reshape(-1, 4),
                                            x, c)
    return out


# --- the registry ----------------------------------------------------------------------------

PAPER = PaperModel()
BRAKE = BrakeModel()
GUARD = GuardModel()

#: The registered rule models, by name.
RULE_MODELS: dict[str, RuleModel] = {m.name: m for m in (PAPER, BRAKE, GUARD)}


def register_rule_model(model: RuleModel) -> RuleModel:
    """Register a user's rule model under its name (a name taken by another model is refused)."""
    if not isinstance(model, RuleModel):
        raise TypeError(f"register_rule_model takes a RuleModel, got {type(model).__name__}")
    if not model.name or not isinstance(model.name, str):
        raise ValueError(f"a rule model needs a non-empty name, got {model.name!r}")
    old = RULE_MODELS.get(model.name)
    if old is not None and old is not model:
        raise ValueError(f"rule model name {model.name!r} is already registered")
    RULE_MODELS[model.name] = model
    return model


def get_rule_model(model: str | RuleModel | None) -> RuleModel:
    """The :class:`RuleModel` of a name or object (None: the paper's); an unknown name names the known ones."""
    if model is None:
        return PAPER
    if isinstance(model, RuleModel):
        return model
    if isinstance(model, str) and model in RULE_MODELS:
        return RULE_MODELS[model]
    raise ValueError(f"unknown rule model {model!r}; known rule models: {sorted(RULE_MODELS)}")
