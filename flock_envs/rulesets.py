"""Rule sets: the expert model BREAM, the shipped BRIAN rules, and the JSON rules format.

A rules file is JSON::

    {"format": "flock_envs.rules/1",
     "name": "brian_n20",
     "weights": {"free_flight": {"repulsion": 0.9, "alignment": ..., ...},
                 "obstacle_side": {...}, "confined": {...}, "near_target": {...}},
     "meta": {...}}   # free-form: command, seed, package version, fitness, ...

Every rule and every term must be present, every weight a number in [0, 1].
"""

from __future__ import annotations

import json
import os
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .fileio import atomic_write_text
from .params import N_RULES, validate_weights, weights_from_dict, weights_to_dict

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


class RulesFileError(ValueError):
    """A rules file that cannot be read, names the file and the problem."""


def rules_document(weights: Any, *, name: str, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON-ready rules document of one 20-vector."""
    return {"format": FORMAT, "name": name, "weights": weights_to_dict(weights), "meta": dict(meta or {})}


def save_rules(path: str | os.PathLike, weights: Any, *, name: str,
               meta: dict[str, Any] | None = None) -> Path:
    """Write a rules file atomically (temporary file, then rename)."""
    text = json.dumps(rules_document(weights, name=name, meta=meta), indent=2) + "\n"
    return atomic_write_text(path, text)


def parse_rules(doc: Any, *, source: str = "<rules>") -> tuple[np.ndarray, dict[str, Any]]:
    """Validate a rules document; return ``(20-vector, meta)``."""
    if not isinstance(doc, dict):
        raise RulesFileError(f"{source}: a rules file must hold a JSON object, got {type(doc).__name__}")
    if doc.get("format") != FORMAT:
        raise RulesFileError(f"{source}: 'format' must be {FORMAT!r}, got {doc.get('format')!r}")
    if "weights" not in doc:
        raise RulesFileError(f"{source}: missing 'weights'")
    try:
        vec = weights_from_dict(doc["weights"])
    except (TypeError, ValueError) as exc:
        raise RulesFileError(f"{source}: {exc}") from None
    meta = doc.get("meta", {})
    if not isinstance(meta, dict):
        raise RulesFileError(f"{source}: 'meta' must be an object, got {type(meta).__name__}")
    return vec, {"name": doc.get("name", ""), **meta}


def load_rules(path: str | os.PathLike) -> tuple[np.ndarray, dict[str, Any]]:
    """Read and validate a rules file; errors name the file and the problem."""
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
    return parse_rules(doc, source=str(path))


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
    res = resources.files("flock_envs").joinpath("rules", name)
    try:
        doc = json.loads(res.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise RulesFileError(f"{res}: cannot read shipped rules ({exc})") from None
    return parse_rules(doc, source=str(res))


def brian(n_agents: int | None = None) -> np.ndarray:
    """A shipped BRIAN 20-vector: tuned for ``n_agents`` (20, 60 or 100), or the generalist.

    ``brian()`` is the generalist, tuned on 20, 60 and 100 robots at once (meant for any
    size); ``brian(n)`` the rule set tuned for n robots alone.
    """
    vec, _ = brian_rules(n_agents)
    return vec


def resolve_rules(spec: str | os.PathLike | Any, n_agents: int = 20) -> tuple[np.ndarray, str]:
    """``"bream"``, ``"brian"`` (for ``n_agents``; the generalist for other sizes), ``"brian-generalist"``,
    a rules-file path, or a 20-vector -> (vector, label)."""
    if isinstance(spec, (str, os.PathLike)):
        key = str(spec)
        if key.lower() == "bream":
            return BREAM.copy(), "BREAM"
        if key.lower() == "brian":  # the per-size rules where they ship, else the generalist
            if n_agents in shipped_sizes():
                return brian(n_agents), f"BRIAN (n={n_agents})"
            return brian(), "BRIAN (generalist)"
        if key.lower() == "brian-generalist":
            return brian(), "BRIAN (generalist)"
        vec, meta = load_rules(key)
        return vec, meta.get("name") or Path(key).stem
    return validate_weights(spec)[0], "custom"
