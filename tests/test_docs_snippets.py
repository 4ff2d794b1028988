"""Every quick Python snippet of README.md and docs/ runs as written.

Convention: each fenced block opened with a line that is exactly three backticks followed by
``python`` is a snippet and runs on its own (a fresh namespace, the working directory a temporary
folder, so nothing is written into the repository). A block that is too long for the test suite
(a full tuning run, a 3M-step PPO training) is marked by the HTML comment
``<!-- snippet: skip REASON -->`` on the line just before its fence, REASON saying why. Blocks in
other languages (``bash``, indented command lines) are not run.

The registries a snippet may extend (scenario names, Gymnasium ids) are restored after each
snippet, so the snippets cannot leak into the other tests of the same process.
"""

from __future__ import annotations

import re
import unicodedata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]

_FENCE = re.compile(r"^(`{3,})(\S*)\s*$")
_SKIP = re.compile(r"^<!--\s*snippet:\s*skip\b(.*?)-->\s*$")


def extract_snippets(text: str) -> list[tuple[int, str, str | None]]:
    """The Python blocks of one Markdown text.

    Args:
        text: the Markdown source.

    Returns:
        ``(line, code, skip_reason)`` per ``python`` block, ``line`` the 1-based line of its
        opening fence and ``skip_reason`` ``None`` unless the block is marked to be skipped.

    Raises:
        ValueError: an unclosed fence, or a skip marker without a reason or not followed
            by a ``python`` block.
    """
    lines = text.split("\n")
    snippets = []
    i = 0
    pending_skip: tuple[int, str] | None = None
    while i < len(lines):
        line = lines[i]
        skip = _SKIP.match(line.strip())
        if skip:
            reason = skip.group(1).strip()
            if not reason:
                raise ValueError(f"line {i + 1}: a snippet skip marker must say why")
            pending_skip = (i + 1, reason)
            i += 1
            continue
        fence = _FENCE.match(line)
        if fence:
            ticks, lang = fence.groups()
            end = i + 1
            while end < len(lines) and lines[end].strip() != ticks:
                end += 1
            if end == len(lines):
                raise ValueError(f"line {i + 1}: unclosed code fence")
            if lang == "python":
                reason = pending_skip[1] if pending_skip else None
                snippets.append((i + 1, "\n".join(lines[i + 1:end]) + "\n", reason))
            elif pending_skip:
                raise ValueError(f"line {pending_skip[0]}: skip marker not followed by a python block")
            pending_skip = None
            i = end + 1
            continue
        if pending_skip and line.strip():
            raise ValueError(f"line {pending_skip[0]}: skip marker not followed by a python block")
        i += 1
    return snippets


def _all_snippets():
    found = []
    for path in DOC_FILES:
        for line, code, reason in extract_snippets(path.read_text(encoding="utf-8")):
            found.append((path.relative_to(ROOT).as_posix(), line, code, reason))
    return found


SNIPPETS = _all_snippets()
RUNNABLE = [s for s in SNIPPETS if s[3] is None]


def test_the_convention_is_parsed_as_documented():
    text = "\n".join([
        "intro", "```python", "a = 1", "```", "",
        "<!-- snippet: skip trains for an hour -->", "```python", "b = 2", "```",
        "```bash", "echo no", "```", "````python", "```not a fence end", "````",
    ])
    assert extract_snippets(text) == [(2, "a = 1\n", None), (7, "b = 2\n", "trains for an hour"),
                                      (13, "```not a fence end\n", None)]
    with pytest.raises(ValueError, match="must say why"):
        extract_snippets("<!-- snippet: skip -->\n```python\nx = 1\n```")
    with pytest.raises(ValueError, match="not followed by a python block"):
        extract_snippets("<!-- snippet: skip slow -->\ntext\n```python\nx = 1\n```")
    with pytest.raises(ValueError, match="unclosed"):
        extract_snippets("```python\nx = 1\n")


def test_readme_and_docs_have_runnable_snippets():
    # The docs pages exist and most of their Python blocks run: a test that finds nothing
    # to run would pass silently.
    files = {s[0] for s in RUNNABLE}
    assert "README.md" in files
    assert len(RUNNABLE) >= 10, RUNNABLE
    assert len(RUNNABLE) > len(SNIPPETS) - len(RUNNABLE)


@pytest.fixture
def isolated_registries(tmp_path, monkeypatch):
    """A temporary working directory, and every registry (scenarios and their Gymnasium ids, rule
    models, platforms, tuners) restored after."""
    import flock_envs
    import optimizers
    from gymnasium.envs.registration import registry

    monkeypatch.chdir(tmp_path)
    kept = [(table, dict(table)) for table in (flock_envs.SCENARIOS, flock_envs.ENV_IDS, registry,
                                               flock_envs.RULE_MODELS, flock_envs.PLATFORMS, optimizers.TUNERS)]
    # a snippet meets the shipped tuners only, not those another test registered in this process
    for name in [n for n, t in optimizers.TUNERS.items()
                 if not getattr(t.factory, "__module__", "").startswith("optimizers")]:
        del optimizers.TUNERS[name]
    yield tmp_path
    for table, saved in kept:
        table.clear()
        table.update(saved)


@pytest.mark.parametrize("where, line, code", [pytest.param(p, n, c, id=f"{p}:{n}") for p, n, c, _ in RUNNABLE])
def test_snippet_runs_as_written(where, line, code, isolated_registries):
    namespace = {"__name__": "__docs_snippet__"}
    # Padded so that a traceback names the line of the Markdown file.
    exec(compile("\n" * line + code, where, "exec"), namespace)  # noqa: S102 -- our own docs


def _slug(heading: str) -> str:
    """The anchor Python-Markdown's ``toc`` (mkdocs) and GitHub give a plain heading."""
    text = unicodedata.normalize("NFKD", heading.replace("`", "")).encode("ascii", "ignore").decode()
    text = re.sub(r"[^\w\s-]", "", text).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"^(`{3,}).*?^\1\s*$", "", path.read_text(encoding="utf-8"), flags=re.M | re.S)
    return {_slug(m.group(1)) for m in re.finditer(r"^#{1,6}\s+(.+?)\s*$", text, flags=re.M)}


def test_slug_matches_the_toc_extension_on_hand_checked_headings():
    assert _slug("Scenario `tunnel` (the paper's test scenery)") == "scenario-tunnel-the-papers-test-scenery"
    assert _slug("Sensing layer: the five rule vectors of eq. (1)") == "sensing-layer-the-five-rule-vectors-of-eq-1"
    assert _slug("Other tuners: SB3, CMA-ES, Optuna, your own loop") == "other-tuners-sb3-cma-es-optuna-your-own-loop"


def test_readme_links_reach_existing_files_and_headings():
    # mkdocs --strict checks the links between the docs pages; the README is not one of them.
    links = re.findall(r"\]\(([^)\s]+)\)", (ROOT / "README.md").read_text(encoding="utf-8"))
    local = [link for link in links if not re.match(r"[a-z]+://", link)]
    assert len(local) >= 10, local
    for link in local:
        target, _, anchor = link.partition("#")
        path = ROOT / target
        assert path.is_file(), f"README links {link!r}: no file {target}"
        if anchor:
            assert anchor in _anchors(path), f"README links {link!r}: no heading with that anchor in {target}"
