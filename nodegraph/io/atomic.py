"""The atomic-write helper's old home: it lives in the engine now
(:mod:`nodegraph.graph.atomic`), below both the cache and the file formats.
Still imported by nodes/plots.py, io/datafiles.py, io/exr.py and tests/io/test_exr.py."""

import os  # noqa: F401  (tests/io/test_exr.py patches atomic.os)

from ..graph.atomic import atomic_write, atomic_write_text, temp_path_for  # noqa: F401
