"""The benches' figures: matplotlib without a display, and one way to write a figure.

Every ``relief bench --plot`` draws with :func:`pyplot` (the Agg backend, imported only when
a figure is asked for, so a bench without ``--plot`` never loads matplotlib) and writes with
:func:`save_figure`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (no display needed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig: Any, path: str | os.PathLike[str], *, dpi: int = 120) -> None:
    """Lay ``fig`` out tightly, write it to ``path`` (its folder made if need be) at ``dpi``
    and close it."""
    import matplotlib.pyplot as plt
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
