"""Frame lists as compositors write them: ``1001-1100``, ``1001,1010-1020``, ``1-100x5``."""

from __future__ import annotations

import re

#: a frame-number token in a sequence path: ``####``, ``@@@@``, ``%04d``, ``%d``
#: (the number of ``#``/``@`` is the padding; the group holds printf's width)
FRAME_TOKEN = re.compile(r"#+|@+|%0?(\d*)d")

_RANGE = re.compile(r"^\s*(-?\d+)\s*(?:-\s*(-?\d+)\s*(?:x\s*(\d+))?)?\s*$")


def parse_frame_list(text: str) -> list[int]:
    """Frame numbers of ``text``, in the order written, duplicates removed.

    ``A`` is one frame, ``A-B`` every frame from A to B inclusive, ``A-BxN`` every Nth
    frame from A up to B; comma-separated items combine.  Raises ``ValueError`` with
    the offending item.
    """
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"empty frame list {text!r}")
    out: list[int] = []
    seen: set[int] = set()
    for item in text.split(","):
        m = _RANGE.match(item)
        if not m:
            raise ValueError(f"cannot read frame list item {item.strip()!r} "
                             "(write e.g. 1001-1100, 1001,1010-1020 or 1-100x5)")
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) is not None else a
        step = int(m.group(3)) if m.group(3) is not None else 1
        if b < a:
            raise ValueError(f"frame range {item.strip()!r} runs backwards")
        if step < 1:
            raise ValueError(f"frame step in {item.strip()!r} must be at least 1")
        for n in range(a, b + 1, step):
            if n not in seen:
                seen.add(n)
                out.append(n)
    return out


def format_frame_list(frames) -> str:
    """Compact text form of a frame list (runs of consecutive frames as ``A-B``)."""
    frames = sorted(set(int(f) for f in frames))
    if not frames:
        return ""
    parts, start, prev = [], frames[0], frames[0]
    for f in frames[1:]:
        if f == prev + 1:
            prev = f
            continue
        parts.append(f"{start}" if start == prev else f"{start}-{prev}")
        start = prev = f
    parts.append(f"{start}" if start == prev else f"{start}-{prev}")
    return ",".join(parts)
