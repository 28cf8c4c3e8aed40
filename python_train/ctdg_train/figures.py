"""What every figure of the project shares: matplotlib set up to draw into files only, and the
one PNG writer. A figure is written atomically, so a run killed while it plots never leaves
half an image in place of the last whole one.

    from .checkpoint import read_log
    from .figures import plt, save_figure
    log = read_log(run / "log.csv")                  # {"step": [...], "loss": [...], ...}
    fig, ax = plt.subplots()
    ax.plot(log["step"], log["loss"])
    save_figure(fig, run / "loss.png")

Imported lazily by the trainers and the reports: matplotlib is slow to import, and only the end
of a run needs it."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402

from .checkpoint import write_atomically  # noqa: E402

__all__ = ["plt", "save_figure"]


def save_figure(fig: plt.Figure, path: Path, dpi: int = 90) -> None:
    """Writes fig to path as a PNG, atomically, and closes it."""
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=dpi)
    plt.close(fig)
    write_atomically(path, png.getvalue())
