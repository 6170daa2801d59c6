"""The atomic-write helper's old home: it lives in the engine now
(:mod:`nodegraph.graph.atomic`), below both the cache and the file formats."""

import os  # noqa: F401  (tests patch atomic.os)

from ..graph.atomic import (_fsync_path, atomic_write, atomic_write_text,  # noqa: F401
                            describe_os_error, temp_path_for)
