"""One way the run reports write a matplotlib figure (``deploy.report``, ``lead_report``,
``report3d``): laid out, saved as PNG, closed (figures are never shown)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def save_figure(fig: Any, out_dir: Path | str, name: str, files: list[str] | None = None,
                dpi: int = 120) -> str:
    """Tight layout, save ``fig`` as ``out_dir/name`` at ``dpi``, close it; ``name`` is
    appended to ``files`` when given, and returned."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(Path(out_dir) / name, dpi=dpi)
    plt.close(fig)
    if files is not None:
        files.append(name)
    return name
