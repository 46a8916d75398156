"""Reading a CLI's output in tests: click wraps a message at the terminal width (and rich, where it draws,
boxes it), so a message is compared by its words, not by where its lines broke."""

from __future__ import annotations

BOX = "│╭╮╰╯─"


def words(output: str) -> str:
    """``output`` with rich's box drawing removed and every run of whitespace (line breaks too) one space."""
    return " ".join(output.translate({ord(ch): " " for ch in BOX}).split())
