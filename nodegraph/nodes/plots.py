"""Plot sinks (PNG or SVG by the path's extension) and their shared helpers."""

from __future__ import annotations

import os
import tempfile

from ..errors import NodegraphError


def save_figure(fig, path: str) -> None:
    """Save a matplotlib figure atomically; the format follows the extension."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".png", ".svg", ".pdf"):
        raise NodegraphError(f"{path}: plot path must end in .png, .svg or .pdf")
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=ext, dir=folder)
    os.close(fd)
    try:
        fig.savefig(tmp, format=ext[1:], dpi=110, bbox_inches="tight")
        os.replace(tmp, path)
    except OSError as e:
        raise NodegraphError(f"{path}: cannot write plot: {e.strerror or e}") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
        import matplotlib.pyplot as plt
        plt.close(fig)


def new_figure(*args, **kw):
    """A matplotlib figure on the non-interactive Agg backend."""
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    return plt.subplots(*args, **kw)
