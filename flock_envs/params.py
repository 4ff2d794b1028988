"""Every tunable quantity, declared once.

Two kinds of parameters live here:

* the 20 rule weights of the generalised flocking model (4 context rules x 5 terms
  of eq. (1)), declared in :data:`WEIGHTS`. The GA gene space, the Gymnasium Box
  action space and the JSON rules format are all derived from that tuple;
* the physical / simulation constants, declared as fields of the frozen
  :class:`SimConfig` dataclass, each with its unit, bounds and meaning in the
  field metadata. ``evaluate``, both environments and the CLI accept exactly these
  keyword names.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

#: The four context rules R1..R4 (see README, "Decision layer").
RULES: tuple[str, ...] = ("free_flight", "obstacle_side", "confined", "near_target")
#: The five terms of eq. (1), in the paper's order a, b, c, d, e.
TERMS: tuple[str, ...] = ("repulsion", "alignment", "attraction", "obstacle_avoidance", "target")
N_RULES = len(RULES)
N_TERMS = len(TERMS)
N_WEIGHTS = N_RULES * N_TERMS


@dataclass(frozen=True)
class Weight:
    """One rule weight: the gene / action component at ``index``."""

    name: str  # "<rule>.<term>", e.g. "confined.repulsion"
    rule: str
    term: str
    index: int
    low: float = 0.0
    high: float = 1.0
    unit: str = "1"


#: The 20-weight layout: index = rule * 5 + term (rule-major).
WEIGHTS: tuple[Weight, ...] = tuple(
    Weight(name=f"{rule}.{term}", rule=rule, term=term, index=r * N_TERMS + t)
    for r, rule in enumerate(RULES)
    for t, term in enumerate(TERMS)
)
WEIGHT_NAMES: tuple[str, ...] = tuple(w.name for w in WEIGHTS)
WEIGHT_LOW = np.array([w.low for w in WEIGHTS])
WEIGHT_HIGH = np.array([w.high for w in WEIGHTS])


#: Largest swarm accepted by every face (the memory guard, :func:`check_memory`, still bounds what a run allocates).
MAX_AGENTS = 1_000_000
#: Longest episode in steps (``time_limit / dt``): the per-step series of one episode
#: then take at most about 60 MB.
MAX_STEPS = 1_000_000
#: Most memory one simulation may allocate (state, scratch, per-step series, a recorded
#: trajectory), in bytes; the environment variable ``FLOCK_ENVS_MEMORY_LIMIT`` (bytes, or
#: with a suffix ``K``/``M``/``G``/``T``: ``"16G"``) overrides it. A request above it fails
#: with :class:`MemoryLimitError` naming the memory it would need.
MEMORY_LIMIT_BYTES = 8 * 2**30
MEMORY_LIMIT_ENV = "FLOCK_ENVS_MEMORY_LIMIT"
_MEMORY_SUFFIX = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}


class MemoryLimitError(MemoryError, ValueError):
    """A simulation would need more memory than :func:`memory_limit` allows."""


def memory_limit() -> int:
    """The memory limit in force: ``FLOCK_ENVS_MEMORY_LIMIT`` if set, else ``MEMORY_LIMIT_BYTES``."""
    text = os.environ.get(MEMORY_LIMIT_ENV, "").strip()
    if not text:
        return int(MEMORY_LIMIT_BYTES)
    unit = text[-1:].upper() if text[-1:].isalpha() else ""
    try:
        number = float(text[:-1] if unit else text)
        factor = _MEMORY_SUFFIX[unit]
    except (ValueError, KeyError):
        number, factor = math.nan, 1
    if not (math.isfinite(number) and number > 0):
        raise ValueError(f"{MEMORY_LIMIT_ENV} = {text!r} is not a memory size (bytes, or e.g. '512M', '16G')")
    return int(number * factor)


def format_bytes(n: float) -> str:
    """``1.5 GiB``-style size."""
    if n < 1024:
        return f"{n:.0f} B"
    for unit in ("KiB", "MiB", "GiB"):
        n /= 1024
        if n < 1024 or unit == "GiB":
            break
    return f"{n:.3g} {unit}"


def check_memory(what: str, nbytes: float) -> None:
    """Raise :class:`MemoryLimitError` if ``what`` needs more than :func:`memory_limit` bytes."""
    limit = memory_limit()
    if nbytes > limit:
        raise MemoryLimitError(
            f"{what} would need {format_bytes(nbytes)} ({int(nbytes):,} bytes), above the memory limit of "
            f"{format_bytes(limit)} (flock_envs.params.MEMORY_LIMIT_BYTES, or the environment variable "
            f"{MEMORY_LIMIT_ENV}); fly fewer robots, a smaller batch or a shorter episode, or raise the limit")


def check_int(name: str, value: Any, minimum: int, maximum: int | None = None) -> int:
    """``value`` as an int in ``[minimum, maximum]``, or a ValueError naming ``name`` and the value."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum \
            or (maximum is not None and value > maximum):
        bound = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
        raise ValueError(f"{name} must be an int {bound}, got {_short(value)}")
    return int(value)


def check_number(name: str, value: Any, minimum: float = -math.inf) -> float:
    """``value`` as a finite float >= ``minimum``, or a ValueError naming ``name`` and the value."""
    bound = "" if minimum == -math.inf else f" >= {minimum:g}"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a finite number{bound}, got {_short(value)}")
    number = _as_float(value)
    if number is None or not math.isfinite(number) or number < minimum:
        raise ValueError(f"{name} must be a finite number{bound}, got {_short(value)}")
    return number


def _as_float(value: Any) -> float | None:
    """``float(value)``, or None for an int too large for a float (e.g. ``10**400``)."""
    try:
        return float(value)
    except OverflowError:
        return None


def _short(value: Any) -> str:
    """``repr(value)`` on one line, shortened for huge ints, arrays and long texts."""
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape}"
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**30:
        try:
            return f"an int of {len(str(abs(value)))} digits"
        except ValueError:  # beyond Python's limit on int-to-text conversion
            return f"an int of about {int(abs(value).bit_length() * math.log10(2)) + 1} digits"
    try:
        text = " ".join(repr(value).split())
    except ValueError:  # e.g. a list holding such an int
        return f"a {type(value).__name__}"
    return text if len(text) <= 80 else text[:77] + "..."


#: numpy dtype kinds accepted as real numbers: signed and unsigned ints, floats.
_REAL_KINDS = "iuf"


def as_real_array(value: Any, *, name: str) -> np.ndarray:
    """``value`` as a float64 array, accepting real numbers only.

    Strings, booleans, complex numbers, objects (e.g. ints too large for a float) and
    masked arrays (whose mask would be ignored) are refused instead of converted.

    Raises:
        TypeError: naming ``name`` and what was given.
    """
    if isinstance(value, np.ma.MaskedArray):
        raise TypeError(f"{name} must be a plain array of numbers, got a masked array "
                        f"(its mask would be ignored; use .filled() or .compressed())")
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be numeric, got {type(value).__name__}: {exc}") from None
    if raw.dtype.kind not in _REAL_KINDS:
        kind = {"b": "booleans", "c": "complex numbers", "U": "strings", "S": "bytes",
                "O": "Python objects"}.get(raw.dtype.kind, f"dtype {raw.dtype}")
        raise TypeError(f"{name} must be numeric (real ints or floats), got {kind} "
                        f"(dtype {raw.dtype}): {_short(value)}")
    return raw.astype(np.float64, copy=False)


def weight_bounds() -> list[tuple[float, float]]:
    """``[(low, high)] * 20`` in gene order, for optimizers that want bounds as data."""
    return [(w.low, w.high) for w in WEIGHTS]


def validate_weights(weights: Any, *, name: str = "weights") -> np.ndarray:
    """Return ``weights`` as a float64 ``(P, 20)`` array, or raise a clear error.

    Accepts one 20-vector (returned as ``(1, 20)``) or a ``(P, 20)`` array.

    Raises:
        TypeError: not real numbers (strings, booleans, complex, objects, masked arrays).
        ValueError: wrong shape, NaN/inf, or outside ``[low, high]``; the message names
            the offending row, weight name and value.
    """
    arr = as_real_array(weights, name=name)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != N_WEIGHTS or arr.shape[0] < 1:
        raise ValueError(
            f"{name} must have shape ({N_WEIGHTS},) or (P, {N_WEIGHTS}) with P >= 1, "
            f"got shape {np.shape(weights)}"
        )
    bad = ~np.isfinite(arr)
    if bad.any():
        p, k = np.argwhere(bad)[0]
        raise ValueError(f"{name}[{p}] {WEIGHT_NAMES[k]} is {float(arr[p, k])} (must be finite)")
    out = (arr < WEIGHT_LOW) | (arr > WEIGHT_HIGH)
    if out.any():
        p, k = np.argwhere(out)[0]
        raise ValueError(
            f"{name}[{p}] {WEIGHT_NAMES[k]} = {float(arr[p, k])!r} is outside "
            f"[{WEIGHTS[k].low}, {WEIGHTS[k].high}]"
        )
    return arr


def weights_to_dict(vector: Any) -> dict[str, dict[str, float]]:
    """``{rule: {term: weight}}`` for one 20-vector (the JSON rules layout)."""
    vec = validate_weights(vector)[0]
    return {rule: {term: float(vec[r * N_TERMS + t]) for t, term in enumerate(TERMS)}
            for r, rule in enumerate(RULES)}


def weights_from_dict(rules: Mapping[str, Mapping[str, float]]) -> np.ndarray:
    """Inverse of :func:`weights_to_dict`; names every missing or unknown key."""
    if not isinstance(rules, Mapping):
        raise ValueError(f"rules must be a mapping {{rule: {{term: weight}}}}, got {type(rules).__name__}")
    unknown = sorted(set(rules) - set(RULES))
    missing = sorted(set(RULES) - set(rules))
    if unknown or missing:
        raise ValueError(f"rules: unknown rule(s) {unknown}, missing rule(s) {missing}; expected {list(RULES)}")
    vec = np.empty(N_WEIGHTS)
    for r, rule in enumerate(RULES):
        terms = rules[rule]
        if not isinstance(terms, Mapping):
            raise ValueError(f"rules[{rule!r}] must be a mapping {{term: weight}}, got {terms!r}")
        unknown = sorted(set(terms) - set(TERMS))
        missing = sorted(set(TERMS) - set(terms))
        if unknown or missing:
            raise ValueError(f"rules[{rule!r}]: unknown term(s) {unknown}, missing term(s) {missing}")
        for t, term in enumerate(TERMS):
            value = terms[term]
            number = None if isinstance(value, bool) or not isinstance(value, (int, float)) \
                else _as_float(value)
            if number is None:
                raise ValueError(f"rules[{rule!r}][{term!r}] must be a number in [0, 1], got {_short(value)}")
            vec[r * N_TERMS + t] = number
    return validate_weights(vec, name="rules")[0]


def _p(default: float, unit: str, low: float, high: float, doc: str, *, integer: bool = False):
    return field(default=default, metadata={"unit": unit, "low": low, "high": high, "doc": doc,
                                            "integer": integer})


def route_key(lookahead: float, clearance: float, margin: float, margin_cost: float) -> tuple[float, float, float, float]:
    """The settings a route field depends on, ``(lookahead, clearance, margin, margin_cost)`` as floats
    (m, m, m, 1): all 0 without a lookahead (no field), the margin's two 0 without a margin (the
    shortest way, whatever its cost). :attr:`SimConfig.route_key`, the layout batch and the
    scenario's field cache all key on it."""
    if lookahead <= 0:
        return (0.0, 0.0, 0.0, 0.0)
    if margin <= 0:
        return (float(lookahead), float(clearance), 0.0, 0.0)
    return (float(lookahead), float(clearance), float(margin), float(margin_cost))


@dataclass(frozen=True)
class SimConfig:
    """Physical and simulation constants (the one declaration of each).

    Every field carries ``unit``, ``low``, ``high`` and ``doc`` metadata; construction
    validates bounds (and ``time_limit / dt <= MAX_STEPS``) and :meth:`from_kwargs`
    rejects unknown keys. Derived constants
    (number of steps, squared radii) are properties, never re-typed.
    """

    dt: float = _p(0.2, "s", 1e-3, 1.0, "integration / control step")
    time_limit: float = _p(200.0, "s", 1.0, 1e5, "episode truncation time")
    v_max: float = _p(2.0, "m/s", 1e-3, 100.0, "speed limit")
    a_max: float = _p(4.0, "m/s^2", 1e-3, 1000.0, "acceleration limit: |dv| <= a_max * dt per step")
    gain: float = _p(5.0, "1/s", 1e-3, 1000.0,
                     "rule gain: dv = dt * gain * sum_k w_k f_k before the acceleration limit")
    r_repulsion: float = _p(2.0, "m", 0.0, 100.0, "R0: radius of the repulsion zone Z_rep")
    r_alignment: float = _p(4.0, "m", 0.0, 100.0, "R1: outer radius of the alignment zone Z_ali")
    r_attraction: float = _p(8.0, "m", 0.0, 100.0, "R2: outer radius of the attraction zone Z_att")
    r_obstacle: float = _p(4.0, "m", 0.0, 100.0, "R3: obstacle detection radius Z_obs")
    r_near_target: float = _p(15.0, "m", 0.0, 1000.0,
                              "robots closer than this to the target centre use rule R4")
    confined_angle: float = _p(120.0, "deg", 0.0, 180.0,
                               "two obstacle directions at least this far apart mean 'confined' (R3)")
    collision_distance: float = _p(0.4, "m", 0.0, 10.0, "two robots closer than this both die")
    robot_radius: float = _p(0.2, "m", 0.0, 10.0, "a robot closer than this to an obstacle edge dies")
    spawn_spacing: float = _p(1.0, "m", 0.0, 100.0, "minimum distance between spawned robots")
    spawn_density: float = _p(0.25, "1/m^2", 1e-4, 10.0,
                              "lattice cells per square metre of start region (cell side 1/sqrt(density));"
                              " 1.5 cells per robot, so the region grows with N")
    initial_speed: float = _p(0.0, "m/s", 0.0, 100.0,
                              "initial speed, in a random direction per robot")
    heading_min_speed: float = _p(1e-6, "m/s", 0.0, 1.0,
                                  "robots slower than this have no heading (ignored by anisotropy)")
    blocked_lookahead: float = _p(10.0, "m", 0.0, 1000.0,
                                  "context model: > 0 = obstacle_side (R2) when an obstacle edge crosses the "
                                  "straight line to the target within this distance (line of sight, the "
                                  "default); 0 = when an obstacle is within R3 (the first model)")
    route_lookahead: float = _p(0.0, "m", 0.0, 100.0,
                                "target term: > 0 = f5 points at the point this far ahead on the shortest way "
                                "around the static obstacles (a 1 m grid of the cells that keep robot_radius + "
                                "collision_distance from every edge), and the line of sight of blocked_lookahead "
                                "follows it; 0 = straight at the target (the paper)")
    route_margin: float = _p(0.0, "m", 0.0, 50.0,
                             "route: > 0 = the way keeps to the middle of passages: a step into a cell d m from "
                             "the nearest blocked cell (d < route_margin) costs 1 + route_margin_cost * "
                             "(1 - d / route_margin) times its length; 0 = the shortest way")
    route_margin_cost: float = _p(6.0, "1", 0.0, 1000.0,
                                  "route: the extra cost of a step into a cell next to a blocked one, as a "
                                  "multiple of its length (with route_margin > 0)")
    # Realism options (robotsim-like imperfections). Every one is off at its default, and with
    # all of them off an episode is bit for bit the ideal one. See the README, "Realism options".
    position_noise: float = _p(0.0, "m", 0.0, 100.0,
                               "sd of the Gaussian error of each robot's position fix (GPS), per axis; the robot "
                               "uses it for itself and broadcasts it, so every neighbour perceives the same error")
    velocity_noise: float = _p(0.0, "m/s", 0.0, 100.0,
                               "sd of the Gaussian error of each robot's velocity fix, per axis (as position_noise)")
    latency: float = _p(0.0, "s", 0.0, 100.0,
                        "a robot acts on what it perceived this long ago, its own fix included (rounded to whole "
                        "steps of dt)")
    comm_delay: float = _p(0.0, "s", 0.0, 100.0,
                           "neighbours' messages arrive this late (rounded to whole steps); the robot's own fix is "
                           "not delayed (robotsim's communication delay)")
    delay_compensation: float = _p(0.0, "1", 0.0, 1.0,
                                   "dead reckoning of late messages: a neighbour is perceived at its fix plus this "
                                   "share of its fixed velocity times the message's age (comm_delay); 0 = none")
    crowd_brake: float = _p(0.0, "s/m", 0.0, 10.0,
                            "gflock-guard only: a robot whose neighbour guard's cuts cancel (neighbours closing "
                            "in from different sides) caps its speed at v_max * max(crowd_floor, 1 - crowd_brake "
                            "* the cancelled cut speed); 0 = no cap")
    crowd_floor: float = _p(0.3, "1", 0.0, 1.0,
                            "the lowest speed cap of crowd_brake, as a share of v_max")
    guard_delay_margin: float = _p(0.0, "1", 0.0, 4.0,
                                   "gflock-guard only: the neighbour guard adds this times a_max times the age of "
                                   "a neighbour's message (latency + comm_delay, whole steps; at most "
                                   "guard_delay_horizon) to its approach speed, room for a velocity change the "
                                   "robot cannot have seen yet; 0 = none")
    guard_delay_horizon: float = _p(0.2, "s", 0.0, 100.0,
                                    "the longest message age guard_delay_margin counts: beyond it a larger margin "
                                    "only pushes the swarm apart (measured on validation: docs/rule-models.md)")
    late_own_velocity: float = _p(0.0, "1", 0.0, 1.0,
                                  "gflock-brake and gflock-guard only, with comm_delay: 1 = the robot reads its own "
                                  "velocity from its own broadcast, as late as its neighbours' messages (flock_envs "
                                  "0.1, whose braking rule sets were tuned so); 0 = from its own fix, as fresh as its "
                                  "position; 0 or 1")
    sense_period: float = _p(0.0, "s", 0.0, 100.0,
                             "perception is refreshed every this many seconds (rounded to whole steps, at least "
                             "one) and held in between; 0 = every step")
    comm_range: float = _p(0.0, "m", 0.0, 1000.0,
                           "neighbours farther than this are not perceived at all; 0 = unlimited")
    packet_loss: float = _p(0.0, "1", 0.0, 1.0,
                            "chance that a neighbour's message is lost at a refresh, at the reference distance "
                            "(comm_range if set, else r_attraction); it grows as (distance / reference)^2, "
                            "capped at 1")
    accel_noise: float = _p(0.0, "m/s^2", 0.0, 100.0,
                            "sd of a random acceleration on every robot, per axis, drawn anew every step "
                            "(robotsim's outer noise)")
    wind_speed: float = _p(0.0, "m/s", 0.0, 100.0,
                           "mean speed of a uniform wind that carries every robot (ground velocity = own velocity "
                           "+ wind)")
    wind_angle: float = _p(0.0, "rad", -2 * math.pi, 2 * math.pi, "direction the wind blows towards (0 = +x)")
    wind_gust: float = _p(0.0, "m/s", 0.0, 100.0,
                          "sd of the gust, per axis: a correlated (Ornstein-Uhlenbeck) process added to the wind, "
                          "the same for every robot of an episode")
    wind_gust_time: float = _p(5.0, "s", 1e-3, 1e4, "correlation time of the gust process")
    relaxation_time: float = _p(0.0, "s", 0.0, 100.0,
                                "velocity follows the commanded velocity with this time constant (inertia), an "
                                "exact first-order response: the robot moves by its integral over each step; "
                                "0 = at once")
    failure_rate: float = _p(0.0, "1/s", 0.0, 10.0,
                             "hardware failures per robot and second: a failed robot stops where it is, counts as "
                             "dead (reported apart as failure_rate) and becomes an obstacle the others sense and "
                             "die on")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise TypeError(f"config {f.name} must be a number, got {_short(value)}")
            number = _as_float(value)
            low, high = f.metadata["low"], f.metadata["high"]
            if number is None:  # an int beyond float range
                raise ValueError(f"config {f.name} = {_short(value)} is outside [{low}, {high}]")
            if not math.isfinite(number):
                raise ValueError(f"config {f.name} = {value!r} must be finite")
            if not low <= number <= high:
                raise ValueError(f"config {f.name} = {value!r} {f.metadata['unit']} is outside [{low}, {high}]")
            object.__setattr__(self, f.name, number)
        if self.late_own_velocity not in (0.0, 1.0):
            raise ValueError(f"config late_own_velocity = {self.late_own_velocity!r} must be 0 or 1 (a switch)")
        if not self.r_repulsion <= self.r_alignment <= self.r_attraction:
            raise ValueError(
                "zone radii must satisfy r_repulsion <= r_alignment <= r_attraction, got "
                f"{self.r_repulsion}, {self.r_alignment}, {self.r_attraction}")
        if self.max_steps > MAX_STEPS:
            raise ValueError(f"config time_limit / dt = {self.time_limit:g} / {self.dt:g} = {self.max_steps} "
                             f"steps exceeds the maximum of {MAX_STEPS} steps per episode (its per-step "
                             f"series alone, seven 8-byte numbers a step, would need up to "
                             f"{format_bytes(7 * 8 * (self.max_steps + 1))} per "
                             "episode); raise dt or lower time_limit")

    @classmethod
    def from_kwargs(cls, platform: Any = None, **kwargs: Any) -> "SimConfig":
        """Build from keyword names; an unknown key raises ``ValueError`` naming it.

        Args:
            platform: a platform name or :class:`~flock_envs.platforms.Platform` whose values
                come first (``flock_envs.platforms.PLATFORMS``); None: the defaults.
            **kwargs: ``SimConfig`` fields; they override the platform's values.
        """
        if platform is not None:
            from .platforms import platform_fields  # platforms imports this module

            kwargs = platform_fields(platform, **kwargs)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(kwargs) - known)
        if unknown:
            raise ValueError(f"unknown config key(s) {unknown}; valid keys: {sorted(known | {'platform'})}")
        return cls(**kwargs)

    def replace(self, **kwargs: Any) -> "SimConfig":
        return SimConfig.from_kwargs(**{**self.to_dict(), **kwargs})

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    # Derived constants -------------------------------------------------------
    @property
    def max_steps(self) -> int:
        """Number of steps until truncation."""
        return int(math.ceil(self.time_limit / self.dt - 1e-9))

    @property
    def latency_steps(self) -> int:
        """``latency`` in whole steps: the sensing of step k reads the state of step k - latency_steps."""
        return int(round(self.latency / self.dt))

    @property
    def comm_delay_steps(self) -> int:
        """``comm_delay`` in whole steps: neighbours are perceived as of this many steps before the own fix."""
        return int(round(self.comm_delay / self.dt))

    @property
    def guard_delay_age(self) -> float:
        """The message age (s) ``guard_delay_margin`` counts: latency plus comm_delay in whole steps,
        at most ``guard_delay_horizon``."""
        return min((self.latency_steps + self.comm_delay_steps) * self.dt, self.guard_delay_horizon)

    @property
    def guard_delay_speed(self) -> float:
        """The speed (m/s) ``guard_delay_margin`` adds to each neighbour's approach speed:
        ``guard_delay_margin * a_max * guard_delay_age``."""
        return self.guard_delay_margin * self.a_max * self.guard_delay_age

    @property
    def sense_period_steps(self) -> int:
        """``sense_period`` in whole steps (at least 1): perception is refreshed at multiples of it."""
        return max(1, int(round(self.sense_period / self.dt)))

    @property
    def fixes_exact(self) -> bool:
        """Whether what is perceived is the exact current state (no fix error, delay or hold)."""
        return (self.position_noise == 0 and self.velocity_noise == 0 and self.latency_steps == 0
                and self.comm_delay_steps == 0 and self.sense_period_steps == 1)

    @property
    def perception_ideal(self) -> bool:
        """Whether robots perceive the exact current state of every neighbour (also no range or loss)."""
        return self.fixes_exact and self.comm_range == 0 and self.packet_loss == 0

    @property
    def ideal(self) -> bool:
        """Whether every realism option is off (the episode is the ideal one, bit for bit)."""
        return (self.perception_ideal and self.accel_noise == 0 and self.wind_speed == 0
                and self.wind_gust == 0 and self.relaxation_time == 0 and self.failure_rate == 0)

    @property
    def clearance(self) -> float:
        """``robot_radius + collision_distance`` (m): the distance from every edge a way must keep
        (the ``random`` family's solvability check and the route of ``route_lookahead``)."""
        return self.robot_radius + self.collision_distance

    @property
    def route_key(self) -> tuple[float, float, float, float]:
        """What the route field of ``route_lookahead`` depends on: ``(lookahead, clearance, margin,
        margin_cost)`` (m, m, m, 1); all 0 when the target term points straight at the target, the
        margin's two 0 without a margin."""
        return route_key(self.route_lookahead, self.clearance, self.route_margin, self.route_margin_cost)

    @property
    def confined_cos_half(self) -> float:
        """cos(confined_angle / 2): the largest mean resultant length of the obstacle
        directions that still counts as confined (see ``flock_envs.sensing``)."""
        return math.cos(math.radians(self.confined_angle) / 2.0)


#: Robotsim-like levels of every realism option (Vasarhelyi et al.'s unit model, scaled to this
#: model's 2 m/s robots): ``evaluate(w, **ROBOTSIM_LIKE)``, ``SimConfig(**ROBOTSIM_LIKE)``. The
#: robustness sweep (``scripts/robustness.py``) goes from 0 to these levels and beyond.
ROBOTSIM_LIKE: dict[str, float] = {
    "position_noise": 0.2,  # GPS error sd (m), one independent fix per refresh
    "velocity_noise": 0.1,  # velocity fix error sd (m/s)
    "latency": 0.0,  # robotsim delays messages, not the robot's own fix: see comm_delay
    "comm_delay": 1.0,  # robotsim's communication delay (s)
    "sense_period": 0.4,  # fix refresh (s); robotsim's 0.2 s is this model's dt already
    "comm_range": 0.0,  # robotsim's 80 m is far beyond r_attraction: unlimited
    "packet_loss": 0.1,  # at r_attraction, growing with distance squared
    "accel_noise": 0.2,  # outer noise (m/s^2)
    "wind_speed": 0.3,  # mean wind (m/s), 15 % of v_max
    "wind_angle": 1.5707963267948966,  # across the route (+y)
    "wind_gust": 0.2,  # gust sd (m/s)
    "relaxation_time": 1.0,  # velocity response time (s)
    "failure_rate": 2e-4,  # per robot and second: about one failure in 12 episodes of 20 robots
}


def field_bounds(name: str) -> tuple[float, float]:
    """The declared ``(low, high)`` of the SimConfig field ``name`` (ValueError naming it if unknown)."""
    for f in dataclasses.fields(SimConfig):
        if f.name == name:
            return f.metadata["low"], f.metadata["high"]
    raise ValueError(f"no SimConfig field {name!r}")


def config_table() -> list[dict[str, Any]]:
    """Name, unit, bounds, default and meaning of every SimConfig field (for documentation)."""
    return [{"name": f.name, "unit": f.metadata["unit"], "low": f.metadata["low"],
             "high": f.metadata["high"], "default": f.default, "doc": f.metadata["doc"]}
            for f in dataclasses.fields(SimConfig)]
