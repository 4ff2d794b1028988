"""mkdocs hook: serve the figures of ``scripts/results/`` as ``img/NAME`` on the site.

The result scripts write their figures into ``scripts/results/`` (the README shows them from
there); the pages link ``img/NAME``. Adding them as generated files keeps one copy in the
repository and lets ``mkdocs build --strict`` check every image link.
"""

from __future__ import annotations

from pathlib import Path

from mkdocs.structure.files import File, Files

RESULTS = Path(__file__).resolve().parents[2] / "scripts" / "results"
SUFFIXES = {".png", ".gif", ".svg", ".jpg"}


def on_files(files: Files, config) -> Files:
    for path in sorted(RESULTS.iterdir()):
        if path.suffix.lower() in SUFFIXES:
            files.append(File.generated(config, f"img/{path.name}", abs_src_path=str(path)))
    return files
