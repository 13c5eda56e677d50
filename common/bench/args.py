"""The command-line flags every ``relief bench`` shares, built in one place so the benches
spell them alike: ``--json``, ``--quick`` and, where they apply, ``--plot``, ``--repeat``
(``--repeats`` kept as a hidden alias) and ``--frames``."""

from __future__ import annotations

import argparse
from pathlib import Path

from common.cliargs import summary


def _count(text: str) -> int:
    """An argparse type: a whole number of at least 1."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def bench_parser(kind: str, doc: str | None, *, quick: str, json_required: bool = False,
                 plot: str | None = None, repeat: str | None = None,
                 frames: str | None = None) -> argparse.ArgumentParser:
    """The argument parser every ``relief bench KIND`` starts from: the flags they share,
    with one spelling and one help text, to which each bench adds its own.

    ``--json PATH`` (required where ``json_required``), ``--quick`` (``quick`` says what it
    shortens), and where the bench has them ``--plot PATH`` (``plot``: what the figure
    shows), ``--repeat N`` (``repeat``: what is repeated; ``--repeats`` is a hidden alias)
    and ``--frames N`` (``frames``: frames of what). Paths come back as ``Path``, counts as
    ints of at least 1 and None where not given (each bench has its own defaults)."""
    parser = argparse.ArgumentParser(prog=f"relief bench {kind}", description=summary(doc))
    parser.add_argument("--json", type=Path, required=json_required, metavar="PATH",
                        help="write the bench JSON here" + (" (required)" if json_required
                                                            else ""))
    if plot is not None:
        parser.add_argument("--plot", type=Path, metavar="PNG",
                            help=f"write the figure here: {plot}")
    parser.add_argument("--quick", action="store_true", help=f"a short run: {quick}")
    if repeat is not None:
        parser.add_argument("--repeat", type=_count, metavar="N", help=repeat)
        parser.add_argument("--repeats", type=_count, dest="repeat", help=argparse.SUPPRESS)
    if frames is not None:
        parser.add_argument("--frames", type=_count, metavar="N", help=frames)
    return parser
