"""Pose vectors and forward kinematics (thesis 7.3, eq. 7.25; PAPER_NOTES items 11-13).

The pose vector of one tree is ``[phi, r, theta, s]`` of the root's LCAT from frame 1
(translation in polar form), then one relative angle per non-root feature in pre-order
(children visited by name).  The root's transform acts about its reference centroid
``c``::

    x' = s R(theta) (x - c) + c + t,      t = r (cos phi, sin phi)

A child's transform is its parent's transform composed with a rotation by its relative
angle about the parent-child pivot (frame-1 coordinates); children inherit the root's
scale.  Labels: ``<root>.phi``, ``<root>.r``, ``<root>.theta``, ``<root>.s``, then
``<feature>.theta`` per non-root feature; trees follow one another in skeleton order.
"""

from __future__ import annotations

import numpy as np

from ..graph.types import Skeleton, Tree

ROOT_COMPONENTS = ("phi", "r", "theta", "s")


def pose_labels(skeleton: Skeleton) -> list[str]:
    """Column labels of the pose vector of ``skeleton`` (eq. 7.25), all trees."""
    labels: list[str] = []
    for tree in skeleton.trees:
        order = skeleton.preorder(tree)
        labels += [f"{tree.root}.{c}" for c in ROOT_COMPONENTS]
        labels += [f"{f}.theta" for f in order[1:]]
    return labels


def reference_centroid(reference: np.ndarray) -> np.ndarray:
    """Centroid of a reference polygon: the mean of its vertices (the LCAT's centre)."""
    return np.nanmean(np.asarray(reference, dtype=np.float64), axis=0)


def _rot(theta: np.ndarray) -> np.ndarray:
    """(..., 2, 2) rotation matrices."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def tree_transforms(skeleton: Skeleton, tree: Tree, values: np.ndarray,
                    labels: list[str] | tuple[str, ...]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per-feature affine transforms of one tree from frame-1 to each pose.

    ``values`` is ``(frames, dims)`` with columns named by ``labels``.  Returns
    ``{feature: (A, b)}`` with ``A`` of shape ``(frames, 2, 2)`` and ``b`` of shape
    ``(frames, 2)`` such that a frame-1 point ``x`` maps to ``A @ x + b``
    (PAPER_NOTES item 12).
    """
    values = np.atleast_2d(np.asarray(values, dtype=np.float64))
    col = {lab: i for i, lab in enumerate(labels)}
    root = tree.root
    phi = values[:, col[f"{root}.phi"]]
    r = values[:, col[f"{root}.r"]]
    theta = values[:, col[f"{root}.theta"]]
    s = values[:, col[f"{root}.s"]]
    c = reference_centroid(skeleton.features[root].reference)
    t = np.stack([r * np.cos(phi), r * np.sin(phi)], -1)
    A_root = s[:, None, None] * _rot(theta)
    b_root = c + t - A_root @ c
    out = {root: (A_root, b_root)}
    joints = {j.child: j for j in tree.joints}
    for feat in skeleton.preorder(tree)[1:]:
        j = joints[feat]
        A_p, b_p = out[j.parent]
        R = _rot(values[:, col[f"{feat}.theta"]])
        p = j.pivot
        # x -> A_p (p + R (x - p)) + b_p
        A = A_p @ R
        b = A_p @ (p - R @ p) + b_p
        out[feat] = (A, b)
    return out


def forward_kinematics(skeleton: Skeleton, values: np.ndarray,
                       labels: list[str] | tuple[str, ...]) -> dict[str, np.ndarray]:
    """Polygons of every feature at each pose: ``{feature: (frames, vertices, 2)}``.

    The forward map of PAPER_NOTES item 12, the exact inverse of the pose fit on
    noise-free data.
    """
    out: dict[str, np.ndarray] = {}
    for tree in skeleton.trees:
        for feat, (A, b) in tree_transforms(skeleton, tree, values, labels).items():
            ref = skeleton.features[feat].reference
            out[feat] = np.einsum("fij,vj->fvi", A, ref) + b[:, None, :]
    return out
