"""Flags shared by subcommands, derived from the one declaration of each parameter."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any, Callable

from flock_envs.fileio import check_writable_folder, refuse_overwrite
from flock_envs.params import MAX_AGENTS, SimConfig
from flock_envs.platforms import PLATFORMS
from flock_envs.scenarios import SCENARIOS


def int_in(low: int, high: int | None = None) -> Callable[[str], int]:
    """An argparse ``type``: an int in ``[low, high]``; anything else is a usage error naming the value."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid int value: {text[:40]!r}") from None
        if value < low or (high is not None and value > high):
            bound = f">= {low}" if high is None else f"in [{low}, {high}]"
            shown = text if len(text) <= 40 else f"{text[:20]}... ({len(text)} digits)"
            raise argparse.ArgumentTypeError(f"must be an int {bound}, got {shown}")
        return value

    parse.__name__ = "int"  # argparse names the type in its messages
    return parse


#: ``--n-agents``: robots per episode.
n_agents_type = int_in(1, MAX_AGENTS)


def add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    """``--scenario``, ``--n-agents`` and one ``--<field>`` per :class:`SimConfig` field."""
    parser.add_argument("--scenario", default="tunnel", choices=sorted(SCENARIOS),
                        help="scenario name (default: tunnel)")
    parser.add_argument("--n-agents", type=n_agents_type, default=20, metavar="N",
                        help=f"robots per episode, 1..{MAX_AGENTS} (default: 20)")
    add_config_arguments(parser)


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One ``--<field>`` per :class:`SimConfig` field (for commands that choose their own sizes)."""
    group = parser.add_argument_group("simulation constants (default: SimConfig)")
    group.add_argument("--platform", dest="cfg_platform", default=None, choices=sorted(PLATFORMS),
                       help="platform profile: its SimConfig values first, the flags below override them "
                            "(flock_envs.platforms; default: the ideal robot)")
    for f in dataclasses.fields(SimConfig):
        meta = f.metadata
        flags = [f"--{f.name.replace('_', '-')}"] + ([f"--{f.name}"] if "_" in f.name else [])  # both spellings
        group.add_argument(*flags, dest=f"cfg_{f.name}", type=float, default=None,
                           metavar=meta["unit"].upper().replace("/", "_").replace("^", ""),
                           help=f"{meta['doc']} [{meta['unit']}, {meta['low']:g}..{meta['high']:g}, "
                                f"default {f.default}]")


def add_force_argument(parser: argparse.ArgumentParser, what: str = "output files") -> None:
    """``--force``: replace existing outputs instead of refusing."""
    parser.add_argument("--force", action="store_true", help=f"overwrite existing {what}")


def sim_config(args: argparse.Namespace) -> dict[str, Any]:
    """The SimConfig keyword arguments given on the command line (unset ones omitted)."""
    names = ["platform"] + [f.name for f in dataclasses.fields(SimConfig)]
    return {name: getattr(args, f"cfg_{name}") for name in names if getattr(args, f"cfg_{name}", None) is not None}


#: Largest rules file read (a rules file is a few kB).
MAX_RULES_FILE_BYTES = 2**20


def check_input_file(path: Any, what: str, limit: int = MAX_RULES_FILE_BYTES) -> Path:
    """An input file to read whole: no FIFO or device, and at most ``limit`` bytes (a missing file or a
    folder is left to the reader, whose error names it).

    Checked before any read, so ``/dev/zero`` or a FIFO is refused at once instead of read for ever.
    """
    import os
    import stat

    from flock_envs.params import format_bytes

    path = Path(path)
    try:
        st = os.stat(path)
    except OSError:
        return path  # missing or unreadable: the reader says so, naming the file
    if stat.S_ISDIR(st.st_mode):
        return path  # the reader names a folder as such
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{what} {path} is not a regular file (a device, FIFO or socket); refusing to read it")
    if st.st_size > limit:
        raise ValueError(f"{what} {path} is {format_bytes(st.st_size)}, more than a rules file can be "
                         f"({format_bytes(limit)})")
    return path


def check_outputs(paths: dict[str, Any], force: bool) -> None:
    """Check every named output file before any work: no folder in the way, writable,
    and no existing file unless ``force`` (see :func:`flock_envs.fileio.refuse_overwrite`).

    Args:
        paths: ``{flag or name: path}``; None entries are skipped.
        force: allow replacing existing files.
    """
    seen: dict[Path, str] = {}
    for what, path in paths.items():
        if path is None:
            continue
        resolved = Path(path).resolve()
        if resolved in seen:
            raise ValueError(f"{what} and {seen[resolved]} name the same file {path}")
        seen[resolved] = what
        refuse_overwrite(path, force, what=what)


def check_output_folder(folder: Any, names: list[str], force: bool, *, what: str = "--out") -> Path:
    """Check an output folder: not a file, writable, and none of ``names`` in it unless ``force``."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(20, f"{what} {folder} is a file, not a folder")
    check_writable_folder(folder, what=f"{what} {folder}")
    existing = [n for n in names if (folder / n).exists()]
    if existing and not force:
        raise FileExistsError(17, f"{what} {folder} already holds {', '.join(existing)}; pass --force to "
                                  f"overwrite them (other files are left alone)")
    return folder
