"""Printing of interleaved timing runs, shared by the benchmarks."""

from __future__ import annotations

import statistics


def print_medians(times: dict, clock: str, idx: int, unit: str = "s",
                  scale: float = 1.0, digits: int = 3, width: int = 9) -> dict:
    """Print each run kind's median and range of ``t[idx]`` per frame; return medians.

    ``times`` maps a run kind to a list of ``(wall, cpu)`` seconds per frame;
    ``scale`` and ``unit`` choose the printed unit (1e3, "ms" for milliseconds).
    """
    med = {k: statistics.median(t[idx] for t in v) for k, v in times.items()}
    for k, v in times.items():
        lo = min(t[idx] for t in v) * scale
        hi = max(t[idx] for t in v) * scale
        print(f"  {clock:4s} {k:{width}s} {med[k] * scale:{digits + 4}.{digits}f} {unit}/frame "
              f"(median; range {lo:.{digits}f}-{hi:.{digits}f})")
    return med
