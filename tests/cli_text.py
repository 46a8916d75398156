"""Reading a CLI's output in tests: rich draws errors in a box wrapped at the terminal width, so a message
is compared by its words, not by where the box broke its lines."""

from __future__ import annotations

BOX = "│╭╮╰╯─"


def words(output: str) -> str:
    """``output`` with rich's box drawing removed and every run of whitespace (line breaks too) one space."""
    return " ".join(output.translate({ord(ch): " " for ch in BOX}).split())
