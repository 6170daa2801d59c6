"""User-facing errors.

Every error a user can cause (a bad graph file, a wrong param, a missing or corrupt
frame, a degenerate polygon) is a :class:`NodegraphError`.  The CLI prints its message
on one line and exits with status 2; any other exception is a bug and keeps its
traceback.
"""

from __future__ import annotations


class NodegraphError(Exception):
    """Base class of every error a user can cause.

    The message names what is wrong: the node id, the param or port, the file and,
    where it matters, the frame number.
    """


class GraphFileError(NodegraphError):
    """A graph file that is not JSON, fails the schema, or is newer than the code."""


class ValidationError(NodegraphError):
    """A graph that breaks the registry's rules (type, param, port, cycle, ...)."""


class ParamError(ValidationError):
    """A param value of the wrong type or out of its range."""


class PortError(ValidationError):
    """An unknown port, a type mismatch, a missing or doubly connected input."""


class CycleError(NodegraphError):
    """A cycle: in the node graph, or in an articulated structure."""


class ImageIOError(NodegraphError):
    """A missing, truncated, non-EXR or otherwise unreadable/unwritable image."""


class DataFileError(NodegraphError):
    """A tracks, skeleton, pivots or poses file that is malformed."""


class InputDataError(NodegraphError):
    """Input data an algorithm cannot use (too few vertices, collinear polygon, ...)."""


def frame_label(frame: int | None) -> str:
    return "" if frame is None else f" (frame {frame})"
