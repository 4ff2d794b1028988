"""Rule sets: the expert model BREAM, the shipped BRIAN rules, and the JSON rules format.

A rules file is JSON::

    {"format": "flock_envs.rules/1",
     "name": "brian_n20",
     "model": "gflock",            # the rule model (flock_envs.models); absent = "gflock"
     "weights": {"free_flight": {"repulsion": 0.9, "alignment": ..., ...},
                 "obstacle_side": {...}, "confined": {...}, "near_target": {...}},
     "params": {...},              # the model's own parameters (absent for "gflock")
     "config": {"blocked_lookahead": 10.0, ...},   # the controller settings it was tuned with
     "meta": {...}}   # free-form: command, seed, package version, fitness, conditions, ...

Every rule and every term must be present, every weight a number in [0, 1], every own
parameter of the model within its bounds. ``config`` holds the :data:`CONTROLLER_FIELDS` of
the ``SimConfig`` the rules were tuned under (the context model, radii, gains, dead
reckoning): they are applied whenever the rules are flown (:class:`RuleSet`), unless the
caller overrides them. A setting the file does not name is its default, except where its model
says otherwise (``RuleModel.unnamed_settings``: a braking-model file made before
``late_own_velocity`` existed flies with 1, as it was tuned). The world (collision distance, noise, delays, wind) is not part of a
rule set; what it was tuned under is in ``meta``.
"""

from __future__ import annotations

import json
import os
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from dataclasses import dataclass, field

from .fileio import atomic_write_text
from .models import PAPER, RuleModel, get_rule_model
from .params import N_RULES, N_WEIGHTS, SimConfig, weights_from_dict, weights_to_dict

FORMAT = "flock_envs.rules/1"

#: BREAM, the basic rule-based model: classic Reynolds flocking (separation, alignment,
#: cohesion) plus obstacle avoidance and target seeking, with the same weights
#: (a, b, c, d, e) = (1.0, 0.4, 0.005, 0.5, 0.15) in all four contexts: of a coarse grid of
#: uniform weight sets (a in {0.5, 1}, b in {0.1, 0.4, 0.8}, c in {0, 0.005, 0.02, 0.05},
#: d in {0.5, 1}, e in {0.05, 0.15, 0.3, 0.6}), the one with cohesion (c > 0) whose worst
#: fitness over 20, 60 and 100 robots (seeds 0-2) is lowest (``scripts/bream_grid.py``
#: reproduces the choice; without cohesion, c = 0, the grid has a better set, which is no
#: Reynolds model).
BREAM_TERMS = (1.0, 0.4, 0.005, 0.5, 0.15)
BREAM: np.ndarray = np.tile(np.array(BREAM_TERMS), N_RULES)
BREAM.setflags(write=False)


#: The ``SimConfig`` fields that belong to a rule set: how its robots sense and decide. A rules
#: file records them and they are applied when it is flown (the caller's values win).
CONTROLLER_FIELDS: tuple[str, ...] = (
    "dt", "gain", "v_max", "a_max", "r_repulsion", "r_alignment", "r_attraction", "r_obstacle",
    "r_near_target", "confined_angle", "heading_min_speed", "blocked_lookahead", "route_lookahead",
    "route_margin", "route_margin_cost", "delay_compensation", "crowd_brake", "crowd_floor",
    "guard_delay_margin", "guard_delay_horizon", "late_own_velocity")


class RulesFileError(ValueError):
    """A rules file that cannot be read, names the file and the problem."""


def controller_settings(config: SimConfig | dict[str, Any] | None) -> dict[str, float]:
    """The :data:`CONTROLLER_FIELDS` of ``config`` (a ``SimConfig`` or its keyword dict; None: the defaults)."""
    cfg = config if isinstance(config, SimConfig) else SimConfig.from_kwargs(**dict(config or {}))
    return {name: float(getattr(cfg, name)) for name in CONTROLLER_FIELDS}


def settings_differ(a: SimConfig | dict[str, Any] | None, b: SimConfig | dict[str, Any] | None
                    ) -> dict[str, tuple[float, float]]:
    """The :data:`CONTROLLER_FIELDS` in which ``a`` and ``b`` differ (a setting one lacks is its
    default), in that order: name -> (a's value, b's value)."""
    sa, sb = controller_settings(a), controller_settings(b)
    return {k: (sa[k], sb[k]) for k in sa if sa[k] != sb[k]}


@dataclass(frozen=True)
class RuleSet:
    """A parameter vector with its rule model and the controller settings it was tuned with.

    ``evaluate(rule_set)``, ``gflock simulate --rules FILE``, the tuners' workers and the one-robot
    controller fly a ``RuleSet`` with its own model and settings; an env built for one takes them
    as keywords: ``gym.make(..., model=rule_set.model, **rule_set.config)``, and
    ``parallel_env(**rule_set.config)`` for a :class:`~flock_envs.controllers.RuleController`,
    which warns when the env's settings differ from its rule set's.

    Attributes:
        vector: ``(model.dim,)`` the 20 weights, then the model's own parameters.
        model: the :class:`~flock_envs.models.RuleModel`.
        config: controller settings (:data:`CONTROLLER_FIELDS`) to fly it with.
        name: a label.
        meta: provenance (command, versions, conditions, ...).
    """

    vector: np.ndarray
    model: RuleModel = PAPER
    config: dict[str, float] = field(default_factory=dict)
    name: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "vector", self.model.validate(self.vector, name=self.name or "rules")[0])
        unknown = sorted(set(self.config) - set(CONTROLLER_FIELDS))
        if unknown:
            raise ValueError(f"rule set {self.name!r}: config may only hold controller settings "
                             f"{list(CONTROLLER_FIELDS)}, got {unknown}")
        SimConfig.from_kwargs(**self.config)  # every value in bounds

    @property
    def weights(self) -> np.ndarray:
        """The 20 context weights."""
        return self.vector[:N_WEIGHTS]

    def fields(self, **overrides: Any) -> dict[str, Any]:
        """The ``SimConfig`` keywords to fly it with: its settings, then ``overrides``."""
        return {**self.config, **overrides}


def rules_document(weights: Any, *, name: str, meta: dict[str, Any] | None = None,
                   model: str | RuleModel | None = None,
                   config: SimConfig | dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON-ready rules document of one vector of ``model`` (default the paper's 20-vector).

    ``config``: the ``SimConfig`` (or keyword dict) it was tuned under; its controller settings
    are recorded (None: the defaults of this version).
    """
    m = get_rule_model(model)
    vec = m.validate(weights)[0]
    doc: dict[str, Any] = {"format": FORMAT, "name": name, "model": m.name,
                           "weights": weights_to_dict(vec[:N_WEIGHTS])}
    if m.extra:
        doc["params"] = m.params_to_dict(vec)
    doc["config"] = controller_settings(config)
    doc["meta"] = dict(meta or {})
    return doc


def save_rules(path: str | os.PathLike, weights: Any, *, name: str,
               meta: dict[str, Any] | None = None, model: str | RuleModel | None = None,
               config: SimConfig | dict[str, Any] | None = None) -> Path:
    """Write a rules file atomically (temporary file, then rename); see :func:`rules_document`."""
    text = json.dumps(rules_document(weights, name=name, meta=meta, model=model, config=config), indent=2) + "\n"
    return atomic_write_text(path, text)


def parse_ruleset(doc: Any, *, source: str = "<rules>") -> RuleSet:
    """Validate a rules document into a :class:`RuleSet` (a file naming no model is the paper's)."""
    if not isinstance(doc, dict):
        raise RulesFileError(f"{source}: a rules file must hold a JSON object, got {type(doc).__name__}")
    if doc.get("format") != FORMAT:
        raise RulesFileError(f"{source}: 'format' must be {FORMAT!r}, got {doc.get('format')!r}")
    if "weights" not in doc:
        raise RulesFileError(f"{source}: missing 'weights'")
    meta = doc.get("meta", {})
    if not isinstance(meta, dict):
        raise RulesFileError(f"{source}: 'meta' must be an object, got {type(meta).__name__}")
    config = doc.get("config", {})
    if not isinstance(config, dict):
        raise RulesFileError(f"{source}: 'config' must be an object, got {type(config).__name__}")
    name = doc.get("name", "")
    if not isinstance(name, str):
        raise RulesFileError(f"{source}: 'name' must be a string, got {type(name).__name__}")
    try:
        model = get_rule_model(doc.get("model", PAPER.name))
        vec = weights_from_dict(doc["weights"])
        if model.extra:
            vec = np.concatenate([vec, model.params_from_dict(doc.get("params", {}))])
        elif "params" in doc:
            raise ValueError(f"rule model {model.name!r} takes no 'params'")
        # a setting the file does not name: the value its model was tuned with before the setting existed
        config = {**model.unnamed_settings, **{str(k): v for k, v in config.items()}}
        return RuleSet(vec, model, config, name, meta)
    except (TypeError, ValueError) as exc:
        raise RulesFileError(f"{source}: {exc}") from None


def parse_rules(doc: Any, *, source: str = "<rules>") -> tuple[np.ndarray, dict[str, Any]]:
    """Validate a rules document; return ``(vector, meta)`` (meta with its name, model and config)."""
    rs = parse_ruleset(doc, source=source)
    return rs.vector, {"name": rs.name, **rs.meta, "model": rs.model.name, "controller": dict(rs.config)}


def load_rules(path: str | os.PathLike) -> tuple[np.ndarray, dict[str, Any]]:
    """Read and validate a rules file: ``(vector, meta)``; errors name the file and the problem."""
    rs = load_ruleset(path)
    return rs.vector, {"name": rs.name, **rs.meta, "model": rs.model.name, "controller": dict(rs.config)}


def load_ruleset(path: str | os.PathLike) -> RuleSet:
    """Read and validate a rules file into a :class:`RuleSet`; errors name the file and the problem."""
    path = Path(path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise RulesFileError(f"{path}: not a rules file (not UTF-8 text)") from None
    except OSError as exc:
        raise RulesFileError(f"{path}: cannot read rules file ({exc.strerror or exc})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RulesFileError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except RecursionError:
        raise RulesFileError(f"{path}: not a rules file (JSON nested too deeply)") from None
    except ValueError as exc:  # e.g. Python's limit on the digits of an int
        raise RulesFileError(f"{path}: cannot read rules file ({exc})") from None
    return parse_ruleset(doc, source=str(path))


#: File name (in ``flock_envs/rules/``) of the generalist BRIAN, tuned on several sizes at once.
GENERALIST_FILE = "brian_mixed.json"


def shipped_sizes() -> list[int]:
    """Swarm sizes for which per-size BRIAN rules ship with the package."""
    sizes = []
    for entry in resources.files("flock_envs").joinpath("rules").iterdir():
        name = entry.name
        stem = name[len("brian_n"):-len(".json")]
        if name.startswith("brian_n") and name.endswith(".json") and stem.isdigit():
            sizes.append(int(stem))
    return sorted(sizes)


def brian_rules(n_agents: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """The shipped BRIAN rules and their provenance: for ``n_agents`` robots, or the generalist (None)."""
    if n_agents is None:
        name = GENERALIST_FILE
    else:
        sizes = shipped_sizes()
        if n_agents not in sizes:
            raise ValueError(f"no shipped BRIAN rules for n_agents={n_agents}; shipped sizes: {sizes} "
                             "(brian() without a size is the generalist, tuned on all of them at once)")
        name = f"brian_n{n_agents}.json"
    rs = _shipped(name)
    return rs.vector, {"name": rs.name, **rs.meta, "model": rs.model.name, "controller": dict(rs.config)}


def brian(n_agents: int | None = None) -> np.ndarray:
    """A shipped BRIAN 20-vector: tuned for ``n_agents`` (20, 60 or 100), or the generalist.

    ``brian()`` is the generalist, tuned on 20, 60 and 100 robots at once (meant for any
    size); ``brian(n)`` the rule set tuned for n robots alone.
    """
    vec, _ = brian_rules(n_agents)
    return vec


#: File name of ``brian-robust``: one rule set tuned across platforms, map families and sizes.
ROBUST_FILE = "brian_robust.json"
#: File name of ``brian-guard``: ``brian-robust`` with the hard guard of ``gflock-guard``.
GUARD_FILE = "brian_guard.json"
#: File name of ``brian-guard2``: ``brian-guard``'s 40 values re-tuned with a death hinge.
GUARD2_FILE = "brian_guard2.json"
#: File name of ``brian-guard3``: ``brian-guard2`` with the guard's crowd brake (a controller setting).
GUARD3_FILE = "brian_guard3.json"
#: File name of ``brian-guard4``: ``brian-guard3`` with the guard's delay margin (a controller setting).
GUARD4_FILE = "brian_guard4.json"
#: File name of ``brian-guard5``: ``brian-guard4`` reading its own velocity fresh (``late_own_velocity = 0``).
GUARD5_FILE = "brian_guard5.json"
#: The carry-over rule sets by name: (file, label). Each carries its own model and settings.
CARRY_OVER = {"brian-robust": (ROBUST_FILE, "BRIAN-robust"), "brian-guard": (GUARD_FILE, "BRIAN-guard"),
              "brian-guard2": (GUARD2_FILE, "BRIAN-guard2"), "brian-guard3": (GUARD3_FILE, "BRIAN-guard3"),
              "brian-guard4": (GUARD4_FILE, "BRIAN-guard4"), "brian-guard5": (GUARD5_FILE, "BRIAN-guard5")}
#: Every name :func:`ruleset` knows besides a file path.
SHIPPED_NAMES = ("bream", "brian", "brian-generalist", *CARRY_OVER)


def _shipped(name: str) -> RuleSet:
    res = resources.files("flock_envs").joinpath("rules", name)
    try:
        doc = json.loads(res.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise RulesFileError(f"{res}: cannot read shipped rules ({exc})") from None
    return parse_ruleset(doc, source=str(res))


def brian_robust() -> RuleSet:
    """``brian-robust``: the shipped rule set tuned to carry over (see ``docs/rule-models.md``).

    A :class:`RuleSet` (its model and controller settings come with it): fly it with
    ``flock_envs.evaluate(flock_envs.brian_robust(), ...)``.
    """
    return _shipped(ROBUST_FILE)


def brian_guard() -> RuleSet:
    """``brian-guard``: ``brian-robust``'s values with ``gflock-guard``'s hard guard, its six
    parameters chosen on validation (``scripts/guard_rules.py``; see ``docs/rule-models.md``)."""
    return _shipped(GUARD_FILE)


def brian_guard2() -> RuleSet:
    """``brian-guard2``: ``brian-guard``'s 40 values re-tuned over mixed maps, sizes and platforms
    with deaths above 1 % in any cell weighed 21x (``scripts/tune_robust.py --death-target 0.01``;
    two CMA-ES seeds, the one meeting more targets on validation; see ``docs/rule-models.md``)."""
    return _shipped(GUARD2_FILE)


def brian_guard3() -> RuleSet:
    """``brian-guard3``: ``brian-guard2``'s 40 values with the guard's crowd brake (``crowd_brake``,
    chosen on validation by ``scripts/guard_rules.py``): where neighbours close in from different
    sides, the robot slows down (see ``docs/rule-models.md``)."""
    return _shipped(GUARD3_FILE)


def brian_guard4() -> RuleSet:
    """``brian-guard4``: ``brian-guard3`` with the guard's delay margin (``guard_delay_margin``,
    chosen on validation by ``scripts/guard_rules.py``): a neighbour perceived through a late
    message may have changed its velocity since, so it is kept further off (see ``docs/rule-models.md``)."""
    return _shipped(GUARD4_FILE)


def brian_guard5() -> RuleSet:
    """``brian-guard5``: ``brian-guard4``'s values and settings, but under a message delay each robot
    reads its own velocity from its own fix, not from its late broadcast (``late_own_velocity = 0``,
    flock_envs 0.2's default; chosen on validation by ``scripts/guard_rules.py``; see ``docs/rule-models.md``)."""
    return _shipped(GUARD5_FILE)


def ruleset(spec: str | os.PathLike | RuleSet | Any, n_agents: int = 20, model: str | RuleModel | None = None) -> RuleSet:
    """Any way of naming rules -> a :class:`RuleSet`.

    Args:
        spec: ``"bream"``, ``"brian"`` (for ``n_agents`` where a per-size file ships, else the
            generalist), ``"brian-generalist"``, ``"brian-robust"``, ``"brian-guard"``, ``"brian-guard2"``,
            ``"brian-guard3"``, ``"brian-guard4"``, ``"brian-guard5"``, a rules-file path, a ``RuleSet``, or a vector of ``model``.
        n_agents: the swarm size ``"brian"`` is chosen for.
        model: the rule model of a plain vector (default the paper's).
    """
    if isinstance(spec, RuleSet):
        return spec
    if isinstance(spec, (str, os.PathLike)):
        key = str(spec)
        low = key.lower()
        if low == "bream":
            return RuleSet(BREAM.copy(), name="BREAM")
        if low == "brian":  # the per-size rules where they ship, else the generalist
            if n_agents in shipped_sizes():
                rs = _shipped(f"brian_n{n_agents}.json")
                return RuleSet(rs.vector, rs.model, rs.config, f"BRIAN (n={n_agents})", rs.meta)
            low = "brian-generalist"
        if low == "brian-generalist":
            rs = _shipped(GENERALIST_FILE)
            return RuleSet(rs.vector, rs.model, rs.config, "BRIAN (generalist)", rs.meta)
        if low in CARRY_OVER:
            file, label = CARRY_OVER[low]
            rs = _shipped(file)
            return RuleSet(rs.vector, rs.model, rs.config, label, rs.meta)
        rs = load_ruleset(key)
        return rs if rs.name else RuleSet(rs.vector, rs.model, rs.config, Path(key).stem, rs.meta)
    m = get_rule_model(model)
    return RuleSet(m.validate(spec)[0], m, name="custom")


def resolve_rules(spec: str | os.PathLike | Any, n_agents: int = 20) -> tuple[np.ndarray, str]:
    """``"bream"``, ``"brian"`` (for ``n_agents``; the generalist for other sizes), ``"brian-generalist"``,
    a carry-over name (``"brian-robust"``, ``"brian-guard"``, ...: :data:`CARRY_OVER`), a rules-file path,
    or a vector -> (vector, label); see :func:`ruleset`."""
    rs = ruleset(spec, n_agents)
    return rs.vector, rs.name
