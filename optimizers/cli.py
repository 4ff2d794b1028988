"""``gflock``: the command line, the one place that imports both packages.

Each subcommand lives in ``optimizers/commands/<name>.py`` and exposes
``register(subparsers)``, which adds its parser and sets ``func``.

Every failure ends in one line on stderr, ``gflock <command>: error: <problem>``, and
an exit status: 2 for a usage error (a bad argument or input file: ``ValueError``,
``TypeError``, a path that is missing, a folder where a file belongs or the other way
round, an existing output without ``--force``), 1 for a failure while running (any
other ``OSError`` such as a read-only folder, ``RuntimeError``, ``MemoryError``,
``OverflowError``, ``RecursionError``, a missing optional extra; also any other
exception, reported as an internal error, with the traceback when ``GFLOCK_TRACEBACK``
is set), 130 on Ctrl-C. A closed stdout (``gflock simulate | head -1``) ends the
command quietly.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

COMMANDS = ("simulate", "optimize", "reproduce", "train_rl", "transfer", "warmup")

#: Exit statuses.
EXIT_USAGE = 2
EXIT_RUNTIME = 1


def _version() -> str:
    from flock_envs import __version__

    return __version__


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line (the usage is in ``--help``)."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="gflock", description="G-flocking swarm simulator and tuners")
    parser.add_argument("--version", action="version", version=f"%(prog)s (flock_envs) {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"optimizers.commands.{name}").register(sub)
    return parser


def error_line(exc: BaseException) -> str:
    """One line describing ``exc``: an OSError names its file, others give their message."""
    if isinstance(exc, OSError) and exc.strerror:
        where = exc.filename if exc.filename is not None else ""
        return f"{where}: {exc.strerror}" if where != "" else exc.strerror
    if isinstance(exc, RecursionError):
        return "input nested too deeply (recursion limit reached)"
    if isinstance(exc, MemoryError):
        return f"out of memory{': ' + str(exc) if str(exc) else ''}"
    text = str(exc) or type(exc).__name__
    return " ".join(text.split())  # one line, whatever the message held


def _quiet_stdout() -> None:
    """After a broken pipe: point stdout at devnull so the exit flush cannot fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    prefix = f"gflock {args.command}: error:"
    if unknown:
        print(f"{prefix} unrecognized arguments: {' '.join(unknown)} (see gflock {args.command} --help)",
              file=sys.stderr)
        return EXIT_USAGE
    try:
        rc = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not at exit
        return rc
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_RUNTIME
    except KeyboardInterrupt:
        print(f"{prefix} interrupted", file=sys.stderr)
        return 130
    except (ValueError, TypeError, FileNotFoundError, FileExistsError, IsADirectoryError,
            NotADirectoryError) as exc:
        # Bad input: one clear line, no traceback.
        print(f"{prefix} {error_line(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except (OSError, RuntimeError, MemoryError, OverflowError, RecursionError, ImportError) as exc:
        print(f"{prefix} {error_line(exc)}", file=sys.stderr)
        return EXIT_RUNTIME
    except Exception as exc:  # a bug: still one line, the traceback on request
        if os.environ.get("GFLOCK_TRACEBACK"):
            raise
        print(f"{prefix} internal error, please report it ({type(exc).__name__}: {error_line(exc)}; "
              f"GFLOCK_TRACEBACK=1 shows the traceback)", file=sys.stderr)
        return EXIT_RUNTIME


if __name__ == "__main__":
    raise SystemExit(main())
