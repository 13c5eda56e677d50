"""Command-line helpers every ``relief`` subcommand shares, on either side: the one-line
``--help`` summary of a module docstring and the ``--size WxH`` parser."""

from __future__ import annotations

from common.errors import ReliefError

__all__ = ["parse_size", "summary"]


def summary(doc: str | None) -> str:
    """The first line of a module docstring, without reST markup, for ``--help``."""
    return (doc or "").strip().split("\n")[0].replace("``", "")


def parse_size(text: str) -> tuple[int, int]:
    """'720x576' -> (720, 576), for every ``--size`` option; a clear error otherwise."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ReliefError(f"--size must look like 720x576, got '{text}'") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise ReliefError(f"--size {w}x{h} is outside 16..8192 px")
    return w, h
