"""Text from files and users, made safe to show on a terminal.

A rules file's ``name``, a scenario name or a file name is data, not terminal
control: printed raw, an escape sequence in it can recolour, move the cursor,
rewrite the title or hide the lines before it, and a bidirectional override can
make the text read differently from what it is. :func:`printable` shows such
characters as visible escapes, so what is printed is what the file holds.
"""

from __future__ import annotations

import unicodedata
from typing import Any

#: Unicode categories that never print as themselves: control characters (C0, C1,
#: DEL), format characters (bidirectional overrides, zero-width joiners), line and
#: paragraph separators, surrogates, private-use and unassigned code points.
_UNSAFE_CATEGORIES = frozenset({"Cc", "Cf", "Zl", "Zp", "Cs", "Co", "Cn"})

#: Default longest text shown (characters, before the escapes): a label, not a document.
MAX_PRINTABLE = 200


def _escape(ch: str) -> str:
    code = ord(ch)
    if code <= 0xFF:
        return f"\\x{code:02x}"
    if code <= 0xFFFF:
        return f"\\u{code:04x}"
    return f"\\U{code:08x}"


def printable(value: Any, max_len: int | None = MAX_PRINTABLE) -> str:
    """``str(value)`` with every character that would not print as itself shown escaped.

    Control characters (``ESC``, ``CR``, ``BEL``, newlines, C1 codes), format
    characters (bidirectional overrides, zero-width characters), separators,
    surrogates and private-use or unassigned code points become ``\\xNN``,
    ``\\uNNNN`` or ``\\UNNNNNNNN``; a backslash stays one backslash, and every other
    character (letters of any script, spaces, punctuation) is kept. A text longer
    than ``max_len`` characters is cut there and ends in ``...``.

    Args:
        value: what to show (converted with ``str``).
        max_len: the most characters kept before escaping; ``None`` keeps all.

    Returns:
        A single line of printable text.

    Example:
        >>> printable("brian\\x1b[2J")
        'brian\\\\x1b[2J'
    """
    text = str(value)
    cut = max_len is not None and len(text) > max_len
    if cut:
        text = text[:max_len]
    out = "".join(_escape(ch) if unicodedata.category(ch) in _UNSAFE_CATEGORIES else ch for ch in text)
    return out + "..." if cut else out
