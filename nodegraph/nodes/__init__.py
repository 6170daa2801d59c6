"""Node families: each module holds its math as plain numpy functions, then the thin
node classes that expose it.  Importing this package registers every node type."""

import importlib

_MODULES = ("sources", "video", "shapes", "sinks", "synthetic", "tracking", "pivots",
            "structure", "pose", "camera", "track_refine",
            "anticipate", "exaggerate", "timing", "retexture", "futurist", "overlay",
            "plots")

for _name in _MODULES:
    try:
        importlib.import_module(f"{__name__}.{_name}")
    except ModuleNotFoundError as _e:  # a family not written yet
        if _e.name != f"{__name__}.{_name}":
            raise
