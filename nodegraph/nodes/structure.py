"""Articulated structure from pivots (thesis 7.3; docs/thesis.md items 8-10 and 13).

From the pivots of ordered feature pairs (EstimatePivots, 7.2) and their quality terms
(eq. 7.22-7.24), :func:`recover_structure` keeps the pairs that look like true
articulations, merges "A about B" with "B about A" into one joint, resolves cycles,
splits the result into subjects (connected components), picks each subject's root
and builds each feature's reference polygon.  The result is a
:class:`~nodegraph.graph.types.Skeleton`, everything FitPose and PoseToTracks need.

Coordinates are world pixels at "frame 1", the first frame of the tracks (a feature
first seen later: its first visible frame, brought to frame 1 through its parent).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from typing import Callable, Iterable

import networkx as nx
import numpy as np

from ..errors import CycleError, InputDataError, ParamError
from ..graph.types import FeatureRef, Joint, Pivots, Skeleton, Tracks, Tree
from .pose import (TreeModel, _gauss_newton_frames, _lcat_sequence, apply_similarity,
                   refined_fit_residual, similarity_fit)
from .raster import polygon_areas

ON_CYCLE = ("spanning_tree", "max_quality", "error")
PLACEMENTS = ("fit", "frame1")
#: how a pair is decided to be a joint (docs/structure.md)
DECISIONS = ("model_test", "quality")
#: what to do with subjects that rejected pairs connect
ATTACH = ("doll", "none")
#: pairs whose articulation score passes this are joints: 1 is where the Bayesian
#: information criterion prefers "turns about a static pivot" to free motion
DEFAULT_MAX_SCORE = 1.0

log = logging.getLogger("nodegraph")

#: the thesis's decay of eq. 7.24, per pixel of summed error terms (r1 + r2 + Phi).
#: The terms are pixel distances, so k depends on the plate's resolution: 0.1 suits
#: the thesis's PAL-sized footage; scale it by (576 / plate height) for other sizes.
DEFAULT_K = 0.1

#: pairs whose quality Q passes this are joints.  Q = exp(-k sum) >= 0.5 means the
#: summed error terms are below ln 2 / k = 6.9 px at k = 0.1: true joints stay well
#: above it at a pixel of tracking noise (Q >= 0.61 on every synthetic scene at 1 px),
#: and pairs with no common pivot fall far below.  Pairs that hinge near one point
#: without being joined (siblings on one hip, a limb and its grandparent) pass it too;
#: they always close a cycle with the true joints, and the cycle step removes them.
DEFAULT_MIN_QUALITY = 0.5


# ----------------------------------------------------------------------------- quality

def pair_quality(pair, k: float | None = DEFAULT_K) -> float:
    """Q of one ordered pair, eq. 7.24: ``exp(-k (r1 + r2 + Phi))``.

    With ``k=None``, or when r1 or Phi is not finite, the pair's own ``quality`` (as
    EstimatePivots computed it) is used.  r2 is NaN when the reverse pair was not
    estimated; it is then left out, as EstimatePivots does.
    """
    if k is None or not (np.isfinite(pair.r1) and np.isfinite(pair.outside)):
        return float(pair.quality)
    r2 = pair.r2 if np.isfinite(pair.r2) else 0.0
    return float(np.exp(-k * (pair.r1 + r2 + pair.outside)))


@dataclass
class PairDecision:
    """Whether the unordered pair {a, b} is a joint, and why (see :func:`decide_pairs`)."""

    a: str
    b: str
    accepted: bool
    #: the articulation score (worst direction; NaN under the quality rule)
    score: float
    #: the thesis's Q (geometric mean of the directions' Qs)
    quality: float
    #: the ranking weight in (0, 1]: exp(-score) or Q; higher is better
    rank: float
    #: what rejected pairs are attached by, best first: exp(-wander / size), the worst
    #: direction's joint wander over the smaller part's size (a geometric measure: the
    #: scores of rejected pairs are each scaled by their own noise), or Q
    attach_rank: float
    #: every direction has a finite pivot and rotates (not flagged unreliable)
    reliable: bool
    reason: str
    #: {about-feature: pivot of the other about it}, frame-1 coordinates
    estimates: dict
    #: how far the joint sits outside its two polygons (the thesis's Φ, the worst
    #: direction's) over the smaller part's size; 0 when sizes are unknown
    reach: float = 0.0


def decide_pairs(pivots: Pivots, features: Iterable[str], k: float | None = DEFAULT_K,
                 min_quality: float = DEFAULT_MIN_QUALITY, decision: str = "model_test",
                 max_score: float = DEFAULT_MAX_SCORE,
                 sizes: dict[str, float] | None = None) -> list[PairDecision]:
    """Decide every estimated unordered pair {A, B} (docs/structure.md).

    ``decision="model_test"`` (default): a joint when every estimated direction is
    reliable and passes the articulation test, ``score <= max_score`` (EstimatePivots'
    :func:`~nodegraph.nodes.pivots.articulation_test`: "A turns about a static pivot
    in B" against free motion, scaled by the tracks' own noise; 1 is the BIC's
    break-even), so the decision does not depend on the pixel scale.  Pairs with no
    score (pivots files of EstimatePivots version 1, hand-made pivots) fall back to
    the quality rule.  ``decision="quality"``: the thesis's rule (docs/thesis.md items 9-10):
    every direction reliable with Q >= ``min_quality`` (Q recomputed with decay
    ``k``).  Both directions of a real joint have the thesis's four properties, so
    one failing direction rejects the pair.  ``sizes`` (feature: size in pixels)
    gives each decision its scale-free ``reach``.
    """
    if decision not in DECISIONS:
        raise ParamError(f"decision must be one of {', '.join(DECISIONS)}, got {decision!r}")
    features = list(features)
    known = set(features)
    by_pair: dict[frozenset, dict[str, object]] = {}
    for p in pivots.pairs:
        if p.feature not in known or p.about not in known or p.feature == p.about:
            continue
        by_pair.setdefault(frozenset((p.feature, p.about)), {})[p.about] = p
    order = {f: i for i, f in enumerate(features)}
    out = []
    for key in sorted(by_pair, key=lambda s: sorted(order[f] for f in s)):
        directions = by_pair[key]
        a, b = sorted(key, key=order.get)
        qs = [pair_quality(p, k) for p in directions.values()]
        quality = float(np.exp(np.mean(np.log(np.maximum(qs, 1e-300)))))
        unreliable = [p for p in directions.values()
                      if not (p.reliable and np.isfinite(np.asarray(p.pivot)).all())]
        scores = [p.score for p in directions.values()]
        by_test = decision == "model_test" and all(np.isfinite(scores))
        score = float(max(scores)) if by_test else float("nan")
        if unreliable:
            accepted = False
            p = unreliable[0]
            reason = f"{p.feature} about {p.about} is unreliable: {p.note or 'no pivot'}"
        elif by_test:
            accepted = score <= max_score
            worst = max(directions.values(), key=lambda p: p.score)
            reason = "" if accepted else (
                f"score {score:.2f} > max_score {max_score:g}: "
                + (worst.note or f"{worst.feature} about {worst.about}"))
        else:
            worst, q_worst = min(zip(directions.values(), qs), key=lambda pq: pq[1])
            accepted = q_worst >= min_quality
            reason = "" if accepted else (
                f"quality Q = {q_worst:.3f} < min_quality {min_quality:g} "
                f"({worst.feature} about {worst.about})")
        est = {about: np.asarray(p.pivot, dtype=np.float64) for about, p in directions.items()}
        rank = float(np.exp(-score)) if by_test else quality
        wanders = [p.wander for p in directions.values()]
        size = min(sizes.get(a, 0.0), sizes.get(b, 0.0)) if sizes else 0.0
        if by_test and all(np.isfinite(wanders)) and size > 0:
            attach_rank = float(np.exp(-max(wanders) / size))
        else:
            attach_rank = quality
        outside = [p.outside for p in directions.values() if np.isfinite(p.outside)]
        reach = float(max(outside)) / size if outside and size > 0 else 0.0
        out.append(PairDecision(a, b, accepted, score, quality, rank, attach_rank,
                                not unreliable, reason, est, reach))
    return out


def _edge_attributes(d: PairDecision) -> dict:
    return dict(quality=d.quality, rank=d.rank, score=d.score, reach=d.reach,
                pivot=np.mean(list(d.estimates.values()), axis=0), estimates=d.estimates)


def candidate_joints(features: Iterable[str], decisions: list[PairDecision]) -> nx.Graph:
    """The undirected graph of the pairs :func:`decide_pairs` kept (docs/thesis.md items
    9-10).

    Each edge carries ``quality`` (the geometric mean of the two Qs, i.e. eq. 7.24
    with r1 averaged over the two directions), ``rank`` (what cycles are broken by:
    exp(-score) under the model test, else Q), ``score``, ``pivot`` (the midpoint of
    the two estimates, frame-1 world coordinates) and ``estimates`` {about-feature:
    pivot of the other about it}.
    """
    g = nx.Graph()
    g.add_nodes_from(features)
    for d in decisions:
        if d.accepted:
            g.add_edge(d.a, d.b, **_edge_attributes(d))
    return g


def attach_to_dolls(g: nx.Graph, decisions: list[PairDecision], attach: str = "doll",
                    warn: Callable[[str], None] | None = None) -> nx.Graph:
    """One doll per person (issue 12 item 2, issue 17): join the subjects that the
    rejected pairs connect.

    EstimatePivots tests only pairs that stay near each other for most of their life
    (``min_overlap``, ``max_gap``), so a rejected pair between two subjects says a part
    belongs with a doll but turns about no static pivot well enough (shoulders shrug,
    a pelvis turns, a neck barely moves).  With ``attach="doll"`` the rejected pairs
    are taken best first (reliable ones by how little their joint wanders for the
    parts' size, then the unreliable ones) and each
    pair that joins two different subjects becomes a joint, as Kruskal builds a
    spanning tree: through its pivot estimates when the pair is reliable, else at the
    middle of the two parts' overlap (the placeholder pivot of a pair that does not
    turn, whose swing stays near zero, or whose two directions disagree on where the
    joint is: EstimatePivots' ``disagreeing_directions``).  Each attachment is a
    warning naming the part, its score, Q and the threshold.  ``attach="none"`` keeps
    the subjects apart and warns, for each pair of subjects left unjoined, with their best pair (issue 18
    item 4: never fail silently).
    """
    if attach not in ATTACH:
        raise ParamError(f"attach must be one of {', '.join(ATTACH)}, got {attach!r}")
    say = warn or _default_warn
    comp = {f: i for i, c in enumerate(nx.connected_components(g)) for f in c}
    rejected = sorted((d for d in decisions if not d.accepted),
                      key=lambda d: (not d.reliable, -d.attach_rank))
    out = g.copy()
    warned = set()
    for d in rejected:
        ca, cb = comp[d.a], comp[d.b]
        if ca == cb:
            continue
        if attach == "none":
            key = frozenset((ca, cb))
            if key not in warned:
                warned.add(key)
                say(f"{d.a} and {d.b} stay near each other but are left unjointed; their "
                    f"best pair has Q = {d.quality:.3f}, {d.reason} (attach='doll' "
                    "would join them into one doll)")
            continue
        out.add_edge(d.a, d.b, **_edge_attributes(d))
        how = ("through their best pair" if d.reliable else
               "at the placeholder pivot where they meet (their relative motion locates "
               "no joint)")
        say(f"joined {d.a} and {d.b} {how} although the joint is rejected: they stay near "
            f"each other, so they are one doll (Q = {d.quality:.3f}, {d.reason})")
        merged = comp[d.b]
        for f, c in comp.items():
            if c == merged:
                comp[f] = ca
    return out


def _cycle_error(cycles) -> CycleError:
    text = "; ".join(" - ".join(c) for c in cycles)
    return CycleError(f"the articulated structure has a cycle, so time and pose cues "
                      f"cannot be applied to it (features in the cycle: {text}); "
                      f"use on_cycle='spanning_tree' to drop the weakest joints")


def _default_warn(msg: str) -> None:
    warnings.warn(msg, stacklevel=3)


def tree_fit_residual(tracks: Tracks, means: dict, root: str, edges: list[tuple[str, str]],
                      g: nx.Graph, frames: np.ndarray) -> float:
    """Summed squared vertex residual of the articulated fit of one candidate tree
    (``root``, pre-order ``edges``, joints from ``g``) to the tracks at ``frames``."""
    refs, to_frame1 = place_references(tracks, means, [(root, edges)])
    skeleton = Skeleton(trees=(Tree(root, tuple(_joint(g, p, c, to_frame1) for p, c in edges)),),
                        features={f: FeatureRef(refs[f]) for f in refs})
    model = TreeModel(skeleton, skeleton.trees[0])
    polys = {f: tracks.polygons[f][frames] for f in refs}
    return refined_fit_residual(model, polys)


def _spread_frames(n_frames: int, max_frames: int) -> np.ndarray:
    """Up to ``max_frames`` frame indices spread evenly over ``n_frames`` (ends kept)."""
    return np.unique(np.linspace(0, n_frames - 1, min(n_frames, max_frames)).round()
                     .astype(int))


def _preorder_edges(tree: nx.Graph, root: str) -> list[tuple[str, str]]:
    """(parent, child) edges of ``tree`` from ``root`` in pre-order, children by name."""
    edges, stack, seen = [], [root], {root}
    while stack:
        f = stack.pop()
        kids = sorted(n for n in tree.neighbors(f) if n not in seen)
        seen.update(kids)
        edges.extend((f, c) for c in kids)
        stack.extend(reversed(kids))
    return edges


def best_fitting_spanning_tree(block: nx.Graph, g: nx.Graph, tracks: Tracks, means: dict,
                               max_candidates: int = 16, max_frames: int = 200,
                               max_evaluations: int = 120) -> nx.Graph:
    """The spanning tree of one cyclic block whose articulated fit leaves the least
    squared residual (see :func:`break_cycles`).

    The ``max_candidates`` trees of highest quality product are scored first (all of
    them when the block has no more); then a local search swaps one joint at a time
    (add a dropped joint, drop one joint of the cycle it closes) while that lowers the
    residual, so a true tree that quality alone ranks low is still reached.  Trees
    whose residuals agree to rounding (kinematically equivalent: a closed linkage) are
    ranked by quality.  ``block`` edges carry ``weight = log Q``.
    """
    frames = _spread_frames(tracks.n_frames, max_frames)
    root = next(iter(block.nodes))
    weight = {frozenset(e): block.edges[e]["weight"] for e in block.edges}
    scores: dict[frozenset, float] = {}

    def score(edges: frozenset) -> float:
        if edges not in scores:
            tree = nx.Graph()
            tree.add_nodes_from(block.nodes)
            tree.add_edges_from(tuple(e) for e in edges)
            scores[edges] = tree_fit_residual(tracks, means, root,
                                              _preorder_edges(tree, root), g, frames)
        return scores[edges]

    def key(edges: frozenset):
        # residual first; within rounding of the best, the higher quality product
        return (round(score(edges), 9), -sum(weight[e] for e in edges))

    for i, tree in enumerate(nx.SpanningTreeIterator(block, weight="weight", minimum=False)):
        if i >= max_candidates:
            break
        score(frozenset(frozenset(e) for e in tree.edges))
    best = min(scores, key=key)
    while len(scores) < max_evaluations:
        tree = nx.Graph(tuple(e) for e in best)
        neighbours = []
        for e in weight:
            if e in best:
                continue
            a, b = tuple(e)
            path = nx.shortest_path(tree, a, b)            # the cycle e closes
            for u, v in zip(path, path[1:]):
                neighbours.append((best - {frozenset((u, v))}) | {e})
        if not neighbours:
            break
        budget = max_evaluations - len(scores)
        fresh = [n for n in neighbours if n not in scores][:budget]
        for n in fresh:
            score(n)
        candidate = min(neighbours + [best], key=lambda n: key(n) if n in scores else (np.inf,))
        if candidate == best or score(candidate) >= score(best) * (1 - 1e-9):
            break
        best = candidate
    best = _prefer_reaching_joints(scores, best, g)
    out = nx.Graph()
    out.add_nodes_from(block.nodes)
    out.add_edges_from(tuple(e) for e in best)
    return out


#: trees whose articulated fits leave residuals within this fraction of the best one's
#: are equally good explanations: the parts are not rigid (a bending torso), so the
#: residual's noise floor is the model's misfit, not the tracker's noise
TIE_FRACTION = 0.05


def _prefer_reaching_joints(scores: dict, best: frozenset, g: nx.Graph) -> frozenset:
    """Among the scored trees whose residual is within TIE_FRACTION of the best one's,
    the one whose joints sit most within their polygons (the summed ``reach``: the
    thesis's Φ over the smaller part's size, to 0.001), then the least residual.

    A nearly rigid part (a head on its chest) hinges about as well on the torso as on
    the upper arm beside it, and a bending torso makes the fits differ by a few
    percent either way; the residual alone may then hang the head on the arm.  The
    roto artist's layout decides such near-ties, as the thesis's Φ does: a joint lies
    where its two polygons meet, and the head meets the torso.
    """
    tol = scores[best] * TIE_FRACTION
    ties = [t for t, r in scores.items() if r <= scores[best] + tol]
    if len(ties) < 2:
        return best

    def key(edges):
        return (round(sum(g.edges[tuple(e)]["reach"] for e in edges), 3), scores[edges])

    return min(ties, key=key)


def break_cycles(g: nx.Graph, on_cycle: str = "spanning_tree",
                 warn: Callable[[str], None] | None = None, tracks: Tracks | None = None,
                 means: dict | None = None, max_candidates: int = 16,
                 max_frames: int = 200) -> nx.Graph:
    """Make the joint graph a forest (docs/thesis.md item 10).

    ``on_cycle="error"`` is the thesis's behaviour: a :class:`CycleError` naming the
    features of each cycle.  Otherwise the forest is a spanning tree of each cyclic
    block (biconnected component) of the graph, and a warning names the dropped joints:

    * ``"max_quality"``: the maximum-quality spanning tree (Kruskal on Q), as
      docs/thesis.md item 10 prints it.
    * ``"spanning_tree"`` (default): the block's spanning tree whose articulated fit
      to the tracks leaves the least squared vertex residual (over up to
      ``max_frames`` frames spread over the sequence; the pivots and references of
      each candidate refined by a small bundle adjustment); ties go to quality.  The
      search (:func:`best_fitting_spanning_tree`) scores the ``max_candidates`` trees
      of highest quality product, then swaps joints while the residual drops.
      Every spanning tree of a block has the same number of pose parameters, so this
      is the maximum-likelihood structure.  It matters because Q is a per-pair
      heuristic of consecutive-frame residuals: siblings hinged a few pixels apart
      (both hips or both shoulders of a side-on walker) move relative to each other
      almost about a static pivot, and at a pixel of tracking noise their Q is as good
      as a true joint's.  The whole-structure fit tells them apart because a wrong
      tree leaves a systematic residual on the same vertices, which noise cannot hide
      over many frames.  Without tracks it falls back to ``"max_quality"``.
    """
    if on_cycle not in ON_CYCLE:
        raise ParamError(f"on_cycle must be one of {', '.join(ON_CYCLE)}, got {on_cycle!r}")
    cycles = nx.cycle_basis(g)
    if not cycles:
        return g
    if on_cycle == "error":
        raise _cycle_error(cycles)
    if tracks is not None and means is None:
        means = feature_means(tracks, g.nodes)
    forest = nx.Graph()
    forest.add_nodes_from(g.nodes)
    blocks = [b for b in nx.biconnected_components(g) if len(b) > 2]
    in_block = set()
    notes = []
    order = {f: i for i, f in enumerate(g.nodes)}
    for block in sorted(blocks, key=lambda b: min(order[f] for f in b)):
        sub = nx.Graph()
        sub.add_nodes_from(sorted(block, key=order.get))
        for a, b in g.subgraph(block).edges:
            e = g.edges[a, b]
            sub.add_edge(a, b, weight=float(np.log(max(e["rank"], 1e-300))))
        in_block.update(frozenset(e) for e in sub.edges)
        if on_cycle == "max_quality" or tracks is None:
            best = nx.maximum_spanning_tree(sub, weight="weight", algorithm="kruskal")
        else:
            best = best_fitting_spanning_tree(sub, g, tracks, means, max_candidates,
                                              max_frames)
        forest.add_edges_from(best.edges)
        dropped = sorted(((a, b, g.edges[a, b]) for a, b in sub.edges
                          if not best.has_edge(a, b)),
                         key=lambda e: -e[2]["rank"])
        notes.append(", ".join(
            f"{a}-{b} (" + (f"score={e['score']:.2f}, " if np.isfinite(e["score"])
                            else "") + f"Q={e['quality']:.3f})" for a, b, e in dropped))
    for a, b in g.edges:            # bridges: every joint outside a cyclic block stays
        if frozenset((a, b)) not in in_block:
            forest.add_edge(a, b)
    for a, b in forest.edges:
        forest.edges[a, b].update(g.edges[a, b])
    how = ("the maximum-quality spanning tree" if on_cycle == "max_quality" or tracks is None
           else "the spanning tree that best fits the tracks")
    (warn or _default_warn)(
        f"the articulated structure has cycles; kept {how} and dropped the joints "
        + ", ".join(notes))
    return forest


def feature_size(polygons: np.ndarray) -> float:
    """A feature's size in pixels: the median over its visible frames of sqrt(area)
    (shoelace), the unit reach and gaps are measured in."""
    ok = np.isfinite(polygons).all(axis=(1, 2))
    if not ok.any():
        return 0.0
    return float(np.median(np.sqrt(polygon_areas(polygons[ok]))))


# ----------------------------------------------------------------------------- roots

def mean_displacement(polygons: np.ndarray) -> float:
    """Mean distance of a feature's vertices from where they were in its first
    visible frame, over all frames and vertices where visible (root tie-break)."""
    vis = np.isfinite(polygons).all(-1).any(-1)
    if not vis.any():
        return float("inf")
    first = polygons[int(np.argmax(vis))]
    d = np.linalg.norm(polygons - first[None], axis=-1)
    return float(np.nanmean(d)) if np.isfinite(d).any() else 0.0


def choose_root(component: nx.Graph, displacement: dict[str, float]) -> str:
    """Root of one subject (docs/thesis.md item 10): the feature minimising the longest hop
    count to a leaf (networkx center), ties to the one that moves least, then name."""
    centre = nx.center(component) if component.number_of_nodes() > 1 else list(component)
    return min(centre, key=lambda f: (displacement[f], f))


def _root_overrides(root) -> list[str]:
    if root is None or root == "" or root == []:
        return []
    if isinstance(root, str):
        return [root]
    if isinstance(root, (list, tuple)) and all(isinstance(r, str) for r in root):
        return list(root)
    raise ParamError(f"root must be a feature name or a list of names, got {root!r}")


# ----------------------------------------------------------------------------- references

def procrustes_mean(polygons: np.ndarray, anchor: int | None = None,
                    iterations: int = 20, tol: float = 1e-10) -> np.ndarray:
    """Generalised Procrustes mean of a feature's polygons over all frames, placed at
    its pose in frame ``anchor`` (default: the first visible frame) (docs/thesis.md item 13).

    ``polygons`` is ``(F, V, 2)`` with NaN where hidden.  Each frame is aligned to the
    current mean by a similarity transform (the LCAT model of a rigid feature, using
    the vertices it shows), mapped back, and averaged per vertex; the mean is then
    re-placed at the anchor frame's pose by a similarity fit to that polygon, which
    also fixes the gauge so the iteration converges.  Averaging over frames removes the
    anchor frame's own vertex noise from the shape; only the 4 placement parameters
    carry it, estimated from all its vertices.
    """
    polys = np.asarray(polygons, dtype=np.float64)
    finite = np.isfinite(polys).all(-1)
    usable = finite.sum(-1) >= 2
    if not usable.any():
        raise InputDataError("a feature is never visible with at least two vertices")
    if anchor is None:
        anchor = int(np.argmax(usable))
    # initial mean: the most complete frame (first among equals), moved onto the anchor
    start = int(np.argmax(finite.sum(-1)))
    mean = polys[start].copy()
    if not np.isfinite(mean).all():
        mean = np.where(np.isfinite(mean), mean, np.nanmean(polys, axis=0))
    frames = np.flatnonzero(usable)
    obs = polys[frames]
    for _ in range(iterations):
        s, th, d = similarity_fit(mean, obs)
        # x = s R y + d  =>  y = R^-1 (x - d) / s
        back = apply_similarity(1.0 / s, -th, np.zeros_like(d), obs - d[:, None, :])
        new = np.nanmean(back, axis=0)
        s1, th1, d1 = similarity_fit(new, polys[anchor][None])
        new = apply_similarity(s1[0], th1[0], d1[0], new)
        change = np.nanmax(np.abs(new - mean))
        mean = new
        if change < tol:
            break
    return mean


def _first_visible(polygons: np.ndarray) -> int | None:
    usable = np.isfinite(polygons).all(-1).sum(-1) >= 2
    return int(np.argmax(usable)) if usable.any() else None


def feature_means(tracks: Tracks, features: Iterable[str]) -> dict[str, np.ndarray]:
    """Each feature's Procrustes mean placed at its first visible frame's pose: its
    reference in its own "frame-1" coordinates, where EstimatePivots expresses the
    pivots about it."""
    return {f: procrustes_mean(tracks.polygons[f]) for f in features}


_IDENTITY = (1.0, 0.0, np.zeros(2))


def _compose(outer, inner):
    """Similarity ``outer o inner`` of two ``(s, theta, d)`` maps."""
    s1, t1, d1 = outer
    s2, t2, d2 = inner
    return s1 * s2, t1 + t2, apply_similarity(s1, t1, d1, np.asarray(d2)[None])[0]


def _inverse(sim):
    s, t, d = sim
    return 1.0 / s, -t, -apply_similarity(1.0 / s, -t, np.zeros(2), np.asarray(d)[None])[0]


def place_references(tracks: Tracks, means: dict[str, np.ndarray],
                     trees: list[tuple[str, list[tuple[str, str]]]]):
    """Frame-1 reference polygons of the trees' features (docs/thesis.md items 12-13).

    ``trees`` lists ``(root, [(parent, child), ...])`` with edges in pre-order; ``means``
    are the :func:`feature_means`.  A feature visible in frame 1 keeps its mean (placed
    at its frame-1 pose).  One first seen later (its own "frame 1" is its first
    visible frame) is brought to frame-1 coordinates through its parent: its mean is
    moved to its pose in the first frame k it shares with its parent, then mapped by
    the inverse of the parent's LCAT (reference -> frame k).  A root first seen later
    stays at its first frame.  Returns ``(references, to_frame1)``, the latter the
    similarity ``(s, theta, d)`` from each feature's own frame-1 coordinates to the
    skeleton's (identity for features seen in frame 1), which maps the pivots too.
    """
    refs: dict[str, np.ndarray] = {}
    to_frame1: dict[str, tuple] = {}
    for root, edges in trees:
        refs[root] = means[root]
        to_frame1[root] = _IDENTITY
        for parent, child in edges:
            cp = tracks.polygons[child]
            own = _first_visible(cp)
            pp = tracks.polygons[parent]
            both = ((np.isfinite(cp).all(-1).sum(-1) >= 2) &
                    (np.isfinite(pp).all(-1).sum(-1) >= 2))
            if own == 0 or not both.any():
                refs[child] = means[child]
                to_frame1[child] = _IDENTITY
                continue
            k = int(np.argmax(both))
            # child's own frame-1 coordinates -> world at frame k (its own LCAT) ...
            own_to_k = tuple(v[0] for v in similarity_fit(means[child], cp[k][None]))
            # ... -> skeleton frame 1 (the inverse of the parent's LCAT at frame k)
            parent_lcat = tuple(v[0] for v in similarity_fit(refs[parent], pp[k][None]))
            sim = _compose(_inverse(parent_lcat), own_to_k)
            to_frame1[child] = sim
            refs[child] = apply_similarity(*sim, means[child])
    return refs, to_frame1


def refine_reference_placement(tracks: Tracks, skeleton: Skeleton, iterations: int = 3,
                               max_frames: int = 400) -> Skeleton:
    """Place each reference polygon at its frame-1 pose as the articulated fit over all
    frames sees it, rather than by fitting it to the one noisy frame-1 sample
    (docs/thesis.md item 13).

    Each reference keeps its shape (the Procrustes mean); only its placement, a
    similarity ``x -> a x + d`` (4 parameters per feature), is re-estimated.  With the
    poses fixed, every vertex is linear in those 4 numbers, so one small linear
    least-squares solve per feature over all frames places it; poses (batched
    Gauss-Newton from the LCATs) and placements alternate ``iterations`` times.  The
    joints' pivots are not touched: they stay the midpoints of their two estimates.
    Fitting a placement to one frame's vertices leaves it with that frame's noise
    (about sigma / sqrt(vertices) per parameter), which every re-synthesised frame
    then carries; fitted over the whole sequence it is nearly exact.
    """
    frames = _spread_frames(tracks.n_frames, max_frames)
    refs = {f: np.asarray(r.reference, dtype=np.float64) for f, r in skeleton.features.items()}
    for tree in skeleton.trees:
        if not tree.joints:
            continue               # a rigid subject: its placement is pure gauge
        order = skeleton.preorder(tree)
        polys = {f: tracks.polygons[f][frames] for f in order}
        for _ in range(iterations):
            sk = Skeleton(trees=(tree,), features={f: FeatureRef(refs[f]) for f in order})
            model = TreeModel(sk, sk.trees[0])
            obs = model.gather_all(polys)
            Q, _ = _gauss_newton_frames(model, obs, _lcat_sequence(model, polys), iterations=6)
            ok = np.isfinite(Q).all(1)
            y, Theta, W = model.world_batch(Q[ok])
            s = Q[ok, 3]
            c, sn = np.cos(Theta), np.sin(Theta)
            for i, f in enumerate(order):
                sl = slice(model.offsets[i], model.offsets[i + 1])
                o = obs[ok][:, sl]                                  # (T, v, 2)
                vis = np.isfinite(o).all(-1)
                if vis.sum() < 2:
                    continue
                # world = W_i + A_i (x - P_i),  A_i = s R(Theta_i),  x = a m + d
                A = s[:, None, None] * np.stack([np.stack([c[:, i], -sn[:, i]], -1),
                                                 np.stack([sn[:, i], c[:, i]], -1)], -2)
                m = refs[f]
                Jm = np.stack([-m[:, 1], m[:, 0]], -1)
                cols = [np.einsum("tab,vb->tva", A, m), np.einsum("tab,vb->tva", A, Jm),
                        np.broadcast_to(A[:, None, :, 0], o.shape),
                        np.broadcast_to(A[:, None, :, 1], o.shape)]
                D = np.stack(cols, -1)[vis]                         # (k, 2, 4)
                rhs = (o - W[:, i][:, None] + np.einsum("tab,b->ta", A, model.pivot[i])[:, None])[vis]
                sol, *_ = np.linalg.lstsq(D.reshape(-1, 4), rhs.reshape(-1), rcond=None)
                alpha, beta, dx, dy = sol
                refs[f] = np.stack([alpha * m[:, 0] - beta * m[:, 1] + dx,
                                    beta * m[:, 0] + alpha * m[:, 1] + dy], -1)
    feats = {f: FeatureRef(refs[f], r.layer) for f, r in skeleton.features.items()}
    return Skeleton(trees=skeleton.trees, features=feats, frame1=skeleton.frame1,
                    image_size=skeleton.image_size)


def _joint(g: nx.Graph, parent: str, child: str, to_frame1: dict) -> Joint:
    """The joint of edge parent-child of the candidate graph: each estimate mapped
    from its own feature's frame-1 coordinates to the skeleton's, and their midpoint."""
    e = g.edges[parent, child]
    est = e["estimates"]

    def mapped(about):
        p = est.get(about)
        if p is None:
            return None
        return apply_similarity(*to_frame1.get(about, _IDENTITY), np.asarray(p)[None])[0]

    pp, pc = mapped(parent), mapped(child)
    if pp is None:
        pp = pc
    if pc is None:
        pc = pp
    return Joint(parent=parent, child=child, pivot=(pp + pc) / 2, pivot_parent=pp,
                 pivot_child=pc, quality=e["quality"])


# ----------------------------------------------------------------------------- structure

def recover_structure(tracks: Tracks, pivots: Pivots, k: float | None = DEFAULT_K,
                      min_quality: float = DEFAULT_MIN_QUALITY,
                      on_cycle: str = "spanning_tree", root=None,
                      warn: Callable[[str], None] | None = None,
                      placement: str = "fit", decision: str = "model_test",
                      max_score: float = DEFAULT_MAX_SCORE,
                      attach: str = "doll") -> Skeleton:
    """The articulated structure of the tracked subjects (7.3, docs/thesis.md items 8-13).

    1. Decide each estimated pair (:func:`decide_pairs`): by default the articulation
       test (score <= ``max_score``, scale-free); ``decision="quality"`` is the
       thesis's rule (Q of eq. 7.24, recomputed from r1, r2, Phi with decay ``k``, at
       least ``min_quality``).  Merge "A about B" and "B about A" into one joint at
       the midpoint of the two estimates (:func:`candidate_joints`).  Every rejected
       pair is logged with its reason (``nodegraph`` logger, level INFO).
    2. Cycles: the thesis's error (``on_cycle="error"``), or a spanning tree of each
       cyclic block with a warning naming the dropped joints (:func:`break_cycles`):
       by default the one whose articulated fit best explains the tracks,
       ``"max_quality"`` the maximum-quality one.
    3. Each connected component is a subject; its root is the networkx center, ties to
       the feature that moves least, then by name (:func:`choose_root`); ``root`` (a
       feature name or a list, one per subject at most) overrides.  A feature that
       joins nothing is a rigid subject of its own.
    4. References: the Procrustes mean of each feature's polygons (:func:`feature_means`),
       placed at its frame-1 pose (:func:`place_references`); with ``placement="fit"``
       (default) that pose is then re-estimated from all frames through the articulated
       fit (:func:`refine_reference_placement`), ``"frame1"`` keeps the similarity fit
       to the frame-1 polygon.  Layer: the median of the feature's layers.

    Between steps 2 and 3, ``attach="doll"`` (default) joins the subjects that
    rejected pairs connect, best pair first, with a warning each; ``"none"`` keeps
    them apart with a warning naming the best pair (:func:`attach_to_dolls`).

    ``warn`` receives warning messages (default: :func:`warnings.warn`).
    """
    features = [f for f in tracks.features if _first_visible(tracks.polygons[f]) is not None]
    hidden = [f for f in tracks.features if f not in features]
    if hidden:
        (warn or (lambda m: warnings.warn(m, stacklevel=2)))(
            f"features never visible with two vertices are left out: {', '.join(hidden)}")
    if not features:
        raise InputDataError("no feature of the tracks is ever visible")
    decisions = decide_pairs(pivots, features, k=k, min_quality=min_quality,
                             decision=decision, max_score=max_score,
                             sizes={f: feature_size(tracks.polygons[f]) for f in features})
    for d in decisions:
        if not d.accepted:
            log.info("RecoverStructure: pair %s-%s rejected: %s", d.a, d.b, d.reason)
    g = candidate_joints(features, decisions)
    means = feature_means(tracks, features)
    g = break_cycles(g, on_cycle=on_cycle, warn=warn, tracks=tracks, means=means)
    g = attach_to_dolls(g, decisions, attach=attach, warn=warn)
    overrides = _root_overrides(root)
    for r in overrides:
        if r not in g:
            raise ParamError(f"root {r!r} is not a visible feature of the tracks "
                             f"(features: {', '.join(features)})")
    displacement = {f: mean_displacement(tracks.polygons[f]) for f in features}
    order = {f: i for i, f in enumerate(features)}
    trees_spec = []
    for comp in sorted(nx.connected_components(g), key=lambda c: min(order[f] for f in c)):
        sub = g.subgraph(comp)
        chosen = [r for r in overrides if r in comp]
        if len(chosen) > 1:
            raise ParamError(f"root names {', '.join(chosen)} are in one subject; give at "
                             "most one root per subject")
        r = chosen[0] if chosen else choose_root(sub, displacement)
        trees_spec.append((r, _preorder_edges(sub, r)))    # children by name (item 11)
    refs, to_frame1 = place_references(tracks, means, trees_spec)
    trees = [Tree(root=r, joints=tuple(_joint(g, p, c, to_frame1) for p, c in edges))
             for r, edges in trees_spec]
    feats = {}
    for f in features:
        vis = np.isfinite(tracks.polygons[f]).all(-1).any(-1)
        layer = float(np.median(np.asarray(tracks.layers[f])[vis]))
        feats[f] = FeatureRef(reference=refs[f], layer=layer)
    skeleton = Skeleton(trees=tuple(trees), features=feats, frame1=int(tracks.frames[0]),
                        image_size=tracks.image_size)
    if placement == "fit":
        skeleton = refine_reference_placement(tracks, skeleton)
    return skeleton


# ============================================================================ node

from ..graph.node import Input, Node, Output, Param  # noqa: E402


def _check_root(value) -> None:
    try:
        _root_overrides(value)
    except ParamError as e:
        raise ValueError(str(e)) from None


class RecoverStructure(Node):
    """Recover the articulated doll from pivots and their articulation test (7.3).

    Keeps the pairs that pass the articulation test (``max_score``; or the thesis's
    quality Q, ``decision="quality"``), merges the two directions of each pair into a
    joint, resolves cycles, joins the parts that stay near a doll into it (warns), and
    roots each subject.
    """

    version = 2
    inputs = (Input("tracks", Tracks, "tracked polygons of the subject's parts"),
              Input("pivots", Pivots, "pivot and quality terms per ordered pair"))
    outputs = (Output("skeleton", Skeleton, "joints, roots and reference polygons"),)
    params = (
        Param("decision", "str", "model_test",
              "joint or not: the scale-free articulation test (static pivot against "
              "free motion, scaled by the tracks' noise), or the thesis's quality Q",
              choices=DECISIONS),
        Param("max_score", "float", DEFAULT_MAX_SCORE,
              "model_test: keep pairs whose articulation score is at most this (1: "
              "the BIC's break-even)", min=0.0),
        Param("k", "float", DEFAULT_K,
              "quality: decay of Q = exp(-k (r1 + r2 + Phi)) per pixel (eq. 7.24); "
              "resolution-dependent", min=0.0),
        Param("min_quality", "float", DEFAULT_MIN_QUALITY,
              "quality: keep pairs whose quality Q is at least this", min=0.0, max=1.0),
        Param("attach", "str", "doll",
              "parts near a doll whose joint is rejected: join them through their best "
              "pair (warns), or none (strict; warns with the best pair)", choices=ATTACH),
        Param("on_cycle", "str", "spanning_tree",
              "cycles: keep the spanning tree that best fits the tracks (warns), the "
              "maximum-quality one (warns), or error (the thesis)", choices=ON_CYCLE),
        Param("root", "json", None,
              "root feature override: a name, or a list with one per subject",
              nullable=True, validate=_check_root),
        Param("placement", "str", "fit",
              "reference pose at frame 1: fitted over all frames through the skeleton, "
              "or fitted to the frame-1 polygon alone", choices=PLACEMENTS),
    )

    def compute(self, ctx, tracks, pivots):
        p = ctx.params
        try:
            skeleton = recover_structure(tracks, pivots, k=p["k"],
                                         min_quality=p["min_quality"],
                                         on_cycle=p["on_cycle"], root=p["root"],
                                         warn=ctx.warn, placement=p["placement"],
                                         decision=p["decision"], max_score=p["max_score"],
                                         attach=p["attach"])
        except (CycleError, ParamError, InputDataError) as e:
            raise type(e)(f"{ctx.node_id} (RecoverStructure): {e}") from None
        return {"skeleton": skeleton}
