"""mkdocs hooks: the figures of ``scripts/results/`` on the site, and Sphinx roles in docstrings.

The result scripts write their figures into ``scripts/results/`` (the README shows them from
there); the pages link ``img/NAME`` (``img/FOLDER/NAME`` for a figure in a folder of results). Adding them as generated files keeps one copy in the
repository and lets ``mkdocs build --strict`` check every image link.

The docstrings cross-reference in Sphinx style (``:class:`~flock_envs.Scenario```), which
Markdown renders as the role's text followed by code; the API pages show the name as code.
"""

from __future__ import annotations

import re
from pathlib import Path

from mkdocs.structure.files import File, Files

RESULTS = Path(__file__).resolve().parents[2] / "scripts" / "results"
SUFFIXES = {".png", ".gif", ".svg", ".jpg"}
# ":class:<code>~a.b.C</code>" as Markdown renders a Sphinx role; "~" keeps the last name only.
_ROLE = re.compile(r":(?:class|func|meth|attr|data|mod|exc|obj):<code>(~?)([\w.]+)</code>")


def on_files(files: Files, config) -> Files:
    for path in sorted(RESULTS.rglob("*")):  # a result folder's figures keep their folder: img/FOLDER/NAME
        if path.suffix.lower() in SUFFIXES:
            files.append(File.generated(config, f"img/{path.relative_to(RESULTS).as_posix()}", abs_src_path=str(path)))
    return files


def _role(match: re.Match) -> str:
    tilde, path = match.groups()
    return f"<code>{path.rsplit('.', 1)[-1] if tilde else path}</code>"


def on_page_content(html: str, page, config, files) -> str:
    return _ROLE.sub(_role, html)
