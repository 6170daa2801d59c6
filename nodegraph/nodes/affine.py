"""2-D affine maps evaluated in a fixed order of IEEE operations (the pixels a farm
renders must not depend on the machine, issue 12 item 4).

``points @ A.T + b`` and ``A @ B`` on small matrices go through numpy's BLAS
(OpenBLAS here).  BLAS promises a result, not an operation order: its kernels are
chosen per CPU (DYNAMIC_ARCH), per matrix shape and per thread partitioning, and
the Haswell kernels fuse ``x * a + y * b`` into one FMA (measured: a (V, 2) x (2, 2)
product differs from the two-multiplies-one-add evaluation in about half of the
entries, by one ulp).  A polygon vertex one ulp off moves an exact-coverage pixel of
``subject.matte`` by one float ulp.  The functions here spell every product and sum
out as separate numpy ufunc calls, each rounded once, left to right, so the same
inputs give the same bits on every machine, thread count and library build.
"""

from __future__ import annotations

import numpy as np


def affine_points(A, b, points) -> np.ndarray:
    """``points @ A.T + b`` for ``A`` ``(..., 2, 2)``, ``b`` ``(..., 2)``, points
    ``(..., V, 2)`` (broadcast), as ``(a00 x + a01 y) + b0`` and ``(a10 x + a11 y) +
    b1``: each product and sum rounded once, in that order (no BLAS, no FMA)."""
    A = np.asarray(A, np.float64)
    b = np.asarray(b, np.float64)
    p = np.asarray(points, np.float64)
    x, y = p[..., 0], p[..., 1]
    a = A[..., None, :, :]
    bb = b[..., None, :]
    out_x = np.add(np.multiply(a[..., 0, 0], x), np.multiply(a[..., 0, 1], y)) + bb[..., 0]
    out_y = np.add(np.multiply(a[..., 1, 0], x), np.multiply(a[..., 1, 1], y)) + bb[..., 1]
    return np.stack([out_x, out_y], -1)


def matmul2(A, B) -> np.ndarray:
    """``A @ B`` for stacks of 2 x 2 matrices, ``(A[i,0] B[0,k]) + (A[i,1] B[1,k])``
    per entry (fixed order, no BLAS)."""
    A = np.asarray(A, np.float64)
    B = np.asarray(B, np.float64)
    return A[..., :, 0:1] * B[..., 0:1, :] + A[..., :, 1:2] * B[..., 1:2, :]


def matvec2(A, v) -> np.ndarray:
    """``A @ v`` for stacks of 2 x 2 matrices and 2-vectors (fixed order, no BLAS)."""
    A = np.asarray(A, np.float64)
    v = np.asarray(v, np.float64)
    return A[..., :, 0] * v[..., None, 0] + A[..., :, 1] * v[..., None, 1]
