"""Flags shared by subcommands, derived from the one declaration of each parameter."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from flock_envs.params import SimConfig
from flock_envs.scenarios import SCENARIOS


def add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    """``--scenario``, ``--n-agents`` and one ``--<field>`` per :class:`SimConfig` field."""
    parser.add_argument("--scenario", default="tunnel", choices=sorted(SCENARIOS), help="scenario name")
    parser.add_argument("--n-agents", type=int, default=20, help="robots per episode")
    add_config_arguments(parser)


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One ``--<field>`` per :class:`SimConfig` field (for commands that choose their own sizes)."""
    group = parser.add_argument_group("simulation constants (default: SimConfig)")
    for f in dataclasses.fields(SimConfig):
        meta = f.metadata
        group.add_argument(f"--{f.name.replace('_', '-')}", dest=f"cfg_{f.name}", type=float, default=None,
                           metavar=meta["unit"].upper().replace("/", "_").replace("^", ""),
                           help=f"{meta['doc']} [{meta['unit']}, default {f.default}]")


def sim_config(args: argparse.Namespace) -> dict[str, Any]:
    """The SimConfig keyword arguments given on the command line (unset ones omitted)."""
    return {f.name: getattr(args, f"cfg_{f.name}") for f in dataclasses.fields(SimConfig)
            if getattr(args, f"cfg_{f.name}", None) is not None}
