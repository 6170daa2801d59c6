"""Plot sinks (PNG or SVG by the path's extension) and their shared helpers.

``PlotPoses`` (Figure 7-7, bottom) and ``PlotPoseSpace`` (Figure 7-8) live here; other
families' plots (PlotPivots) use :func:`new_figure` and :func:`save_figure`, or
:func:`plot_figure`, which does both and closes a figure whose drawing fails.
"""

from __future__ import annotations

import os
from contextlib import contextmanager

import numpy as np

from ..errors import InputDataError, NodegraphError, ParamError
from ..graph.framelist import parse_frame_list
from ..graph.node import Input, Node, Param
from ..graph.types import Poses
from ..graph.atomic import atomic_write


PLOT_EXTENSIONS = (".png", ".svg", ".pdf")


def plot_path(value: str) -> None:
    """Param check of a plot sink's ``path``: it ends in .png, .svg or .pdf."""
    if os.path.splitext(value)[1].lower() not in PLOT_EXTENSIONS:
        raise ValueError(f"{value!r}: a plot path must end in .png, .svg or .pdf")


#: the ``path`` param of a plot sink (PlotPoses, PlotPoseSpace), checked by plot_path
PLOT_PATH_PARAM = Param("path", "path", None, "output image (.png or .svg)", required=True,
                        validate=plot_path)


def save_figure(fig, path: str) -> None:
    """Save a matplotlib figure atomically (:func:`~nodegraph.graph.atomic.atomic_write`);
    the format follows the extension.  The figure is closed either way."""
    import matplotlib.pyplot as plt

    try:
        ext = os.path.splitext(path)[1].lower()
        if ext not in PLOT_EXTENSIONS:
            raise NodegraphError(f"{path}: plot path must end in .png, .svg or .pdf")
        atomic_write(path, lambda tmp: fig.savefig(tmp, format=ext[1:], dpi=110,
                                                   bbox_inches="tight"),
                     error=NodegraphError, what=" (plot)")
    finally:
        plt.close(fig)


def new_figure(*args, **kw):
    """A matplotlib figure on the non-interactive Agg backend."""
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    return plt.subplots(*args, **kw)


@contextmanager
def plot_figure(path: str, *args, **kw):
    """``with plot_figure(path, ...) as (fig, axes):`` draw on a :func:`new_figure`
    (same arguments), saved by :func:`save_figure` when the block ends; closed
    unsaved if it raises, so a failed plot leaves no figure open in pyplot."""
    fig, axes = new_figure(*args, **kw)
    try:
        yield fig, axes
    except BaseException:
        import matplotlib.pyplot as plt
        plt.close(fig)
        raise
    save_figure(fig, path)


# ----------------------------------------------------------------------------- pose plots

#: the most components PlotPoses draws when none are named (one panel each)
MAX_DEFAULT_PANELS = 8


#: a component whose values span no more than this, relative to their size (at least
#: 1), never moves beyond float round-off: a static root's theta of 1e-15 rad, its scale
#: of 1 + 4e-15, its r of 2e-12 px
STILL_RELATIVE_SPAN = 1e-9


def moves(values: np.ndarray) -> bool:
    """Whether a component moves beyond float noise (:data:`STILL_RELATIVE_SPAN`)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size < 2:
        return False
    return float(np.ptp(v)) > STILL_RELATIVE_SPAN * max(1.0, float(np.abs(v).max()))


def default_plot_components(poses: Poses, original: Poses | None = None) -> list[str]:
    """What PlotPoses shows unless told: the components an edit touched (anticipation
    windows that were edited, then held components), else every component but the
    roots' phi and r; of those only the ones that move beyond float noise in the
    poses or the original (a panel of a still component is an axis of 1e-14; if none
    moves, all are shown); at most :data:`MAX_DEFAULT_PANELS`."""
    from .anticipate import resolve_components

    notes = poses.annotations.get("anticipation", {})
    chosen = [lab for lab in poses.labels if lab in notes
              and any("skipped" not in w for w in notes[lab].get("windows", []))]
    holds = poses.annotations.get("exaggeration", {}).get("holds", {})
    chosen += [lab for lab in poses.labels if lab in holds and lab not in chosen]
    if not chosen:
        chosen = resolve_components(poses, None, default="no_translation")

    def moving(lab):
        cols = [poses.column(lab)]
        if original is not None and lab in original.labels:
            cols.append(original.column(lab))
        return any(moves(c) for c in cols)

    kept = [lab for lab in chosen if moving(lab)]
    return (kept or chosen)[:MAX_DEFAULT_PANELS]


#: what the marks of a PlotPoses panel mean, for a reader who has not read the thesis
ANTICIPATION_CAPTION = (
    "Anticipation (thesis 7.4.1): a window is a run of frames where the motion "
    "accelerates hard; tau (dotted red line) is its turning point or sudden push. "
    "The edit replaces the working interval, tau to L5: L1 start (at tau), L2 end of "
    "the pause, L3 deepest point of the recoil (the move back against the coming "
    "action), L4 back at the starting value (release), L5 where the edit rejoins the "
    "original; green arrow: the edit's slope leaving L4, red arrow: the original's "
    "slope it matches at L5. Hatched: a window left alone (cut off by the end of the "
    "shot or a gap, too short, or with no room before the next one for a catch-up "
    "without a jump).")

HOLD_CAPTION = ("Grey: frames Exaggerate holds to the original (e.g. a planted foot), "
                "so the edit does not move them.")


def _frame_spans(frames: list[int]) -> list[tuple[int, int]]:
    """Runs of consecutive frame numbers as inclusive (first, last) pairs."""
    spans: list[tuple[int, int]] = []
    for f in sorted(frames):
        if spans and f == spans[-1][1] + 1:
            spans[-1] = (spans[-1][0], f)
        else:
            spans.append((f, f))
    return spans


def plot_poses(path: str, poses: Poses, original: Poses | None = None,
               components=None, title: str = "") -> None:
    """Pose components over time, original (blue) and edited (black), as Figure 7-7
    (bottom): anticipation windows shaded (working interval darker), landmarks L1-L5
    marked, the tangents used at L4 (green) and L5 (red) drawn; frames held by
    Exaggerate shaded grey.  One panel per component; PNG or SVG by extension."""
    from .anticipate import resolve_components

    labels = default_plot_components(poses, original) if components is None else \
        resolve_components(poses, components)
    if not labels:
        raise ParamError("no pose components to plot")
    with plot_figure(path, len(labels), 1, figsize=(11, 2.3 * len(labels) + 0.6),
                     sharex=True, squeeze=False) as (fig, axes):
        antic = poses.annotations.get("anticipation", {})
        holds = poses.annotations.get("exaggeration", {}).get("holds", {})
        for ax, lab in zip(axes[:, 0], labels):
            held = _frame_spans(parse_frame_list(holds[lab])) if lab in holds else []
            for k, (first, last) in enumerate(held):
                ax.axvspan(first - 0.5, last + 0.5, color="0.85", lw=0,
                           label="held" if k == 0 else None)
            windows = antic.get(lab, {}).get("windows", [])
            first_edited = next((k for k, w in enumerate(windows) if "landmarks" in w),
                                None)
            first_skipped = next((k for k, w in enumerate(windows) if "skipped" in w),
                                 None)
            for k, w in enumerate(windows):
                if "skipped" in w:      # cut off by an end of the data, or too short
                    ax.axvspan(w["first"], w["last"], facecolor="none", edgecolor="0.7",
                               hatch="///", lw=0,
                               label="window left alone (see below)"
                               if k == first_skipped else None)
                    continue
                ax.axvspan(w["first"], w["last"], color="#fde6c8", lw=0,
                           label="window: hard acceleration" if k == first_edited else None)
                if "landmarks" in w:
                    L = np.array(w["landmarks"])
                    ax.axvspan(L[0, 0], L[4, 0], color="#f9c784", lw=0, alpha=0.6,
                               label="working interval: edited, tau to L5"
                               if k == first_edited else None)
            if original is not None and lab in original.labels:
                ax.plot(original.frames, original.column(lab), color="tab:blue", lw=1.2,
                        label="original")
            ax.plot(poses.frames, poses.column(lab), color="k", lw=1.2,
                    label="edited" if original is not None else lab)
            shown = [poses.column(lab)] + ([original.column(lab)] if original is not None
                                            and lab in original.labels else [])
            finite = np.concatenate([c[np.isfinite(c)] for c in shown])
            value_range = float(np.ptp(finite)) if finite.size else 1.0
            value_range = value_range if value_range > 0 else 1.0
            first_marked = True
            for w in windows:
                if "landmarks" not in w:
                    continue
                L = np.array(w["landmarks"])
                ax.plot(L[:, 0], L[:, 1], "o", ms=4, mfc="tab:red", mec="none",
                        label="landmarks L1-L5" if first_marked else None)
                if first_marked:
                    for i, (t, v) in enumerate(L):
                        ax.annotate(f"L{i + 1}", (t, v), textcoords="offset points",
                                    xytext=(3, 4), fontsize=7, color="tab:red")
                # the Hermite segment's end tangents: over the segment's duration, but no
                # taller than a tenth of the panel's value range
                span = max(L[4, 0] - L[3, 0], 1.0)
                for (t, v), slope, colour in ((L[3], w["slope_L4"], "tab:green"),
                                              (L[4], w["slope_L5"], "tab:red")):
                    dt = span if abs(slope) * span <= 0.1 * value_range else \
                        0.1 * value_range / abs(slope)
                    ax.annotate("", xy=(t + dt, v + slope * dt), xytext=(t, v),
                                arrowprops=dict(arrowstyle="->", color=colour, lw=1.2))
                ax.axvline(w["tau"], color="tab:red", lw=0.6, ls=":",
                           label="tau" if first_marked else None)
                if first_marked:   # legend entries for the arrows (proxies: no data)
                    ax.plot([], [], color="tab:green", lw=1.2, label="slope leaving L4")
                    ax.plot([], [], color="tab:red", lw=1.2, label="slope matched at L5")
                first_marked = False
            ax.set_ylabel(lab, fontsize=9)
            ax.grid(alpha=0.3)
            ax.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=7,
                      framealpha=0.8)
        axes[-1, 0].set_xlabel("frame")
        if title:
            axes[0, 0].set_title(title)
        caption = pose_plot_caption(poses, labels)
        if caption:
            import textwrap
            # below the bottom axis's "frame" label (the tight bounding box grows to it)
            fig.text(0.01, -0.02, textwrap.fill(caption, 150), ha="left", va="top",
                     fontsize=7.5, color="0.25")


def pose_plot_caption(poses: Poses, labels) -> str:
    """The caption under a PlotPoses figure: what its marks mean, for what it shows
    (anticipation windows, held frames); empty if it shows neither."""
    antic = poses.annotations.get("anticipation", {})
    holds = poses.annotations.get("exaggeration", {}).get("holds", {})
    parts = []
    if any(antic.get(lab, {}).get("windows") for lab in labels):
        parts.append(ANTICIPATION_CAPTION)
    if any(lab in holds for lab in labels):
        parts.append(HOLD_CAPTION)
    return " ".join(parts)


def pose_space_projection(poses: Poses, original: Poses | None = None, dims: int = 2
                          ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Coordinates of ``original`` and ``poses`` along the first ``dims`` principal axes
    of the original's detrended, standardised pose space without the roots' phi and r
    (the eigenmodel Exaggerate uses, docs/thesis.md item 18), centred on its mean.

    Returns ``(edited, original_or_None, explained)`` with ``explained`` the fraction
    of variance of each shown axis.  Without ``original``, ``poses`` builds the model.
    """
    from .exaggerate import exaggeration_components, pose_eigenmodel

    base = original if original is not None else poses
    # the same components Exaggerate modelled (its noise floor), when it made these
    floor = poses.annotations.get("exaggeration", {}).get("noise_floor", 0.0)
    model = pose_eigenmodel(base.values, base.times, exaggeration_components(base),
                            noise_floor=floor)
    if model.columns.size < dims:
        raise InputDataError(f"the pose space has {model.columns.size} varying components; "
                             f"cannot show {dims} principal axes")
    cols = [base.labels[i] for i in model.columns]
    missing = [c for c in cols if c not in poses.labels]
    if missing:
        raise InputDataError(f"edited poses lack components {', '.join(missing)}")
    # the edited poses may order or extend columns differently: align by label
    align = np.full((len(poses.frames), len(base.labels)), np.nan)
    for i, lab in enumerate(base.labels):
        if lab in poses.labels:
            align[:, i] = poses.column(lab)
    edited = model.project(align, poses.times, dims)
    orig = model.project(base.values, base.times, dims) if original is not None else None
    return edited, orig, model.explained[:dims]


def _arrowheads(ax, xy: np.ndarray, colour: str, every: int, three_d: bool,
                size: float = 1.0) -> None:
    """Arrowheads along a trajectory showing the direction of time (``size``: the 3-D
    arrows' length in data units; 2-D heads are sized in points)."""
    idx = np.arange(every // 2, len(xy) - 1, every)
    for i in idx:
        a, b = xy[i], xy[i + 1]
        if not (np.isfinite(a).all() and np.isfinite(b).all()):
            continue
        if three_d:
            d = b - a
            norm = np.linalg.norm(d)
            if norm > 0:
                ax.quiver(*a, *(d / norm * size), color=colour, arrow_length_ratio=0.6,
                          lw=1.2)
        else:
            ax.annotate("", xy=b, xytext=a,
                        arrowprops=dict(arrowstyle="-|>", color=colour, lw=0,
                                        mutation_scale=12))


def plot_pose_space(path: str, poses: Poses, original: Poses | None = None,
                    dims: int = 2, title: str = "") -> None:
    """Figure 7-8: the pose trajectory on the first 2 or 3 principal axes, original
    (blue) and edited (red), mean at the origin, arrowheads showing time's direction."""
    edited, orig, explained = pose_space_projection(poses, original, dims)
    three_d = dims == 3
    with plot_figure(path, figsize=(7, 6.5),
                     subplot_kw={"projection": "3d"} if three_d else None) as (fig, ax):
        every = max(len(edited) // 24, 1)
        shown = np.concatenate([xy for xy in (edited, orig) if xy is not None])
        shown = shown[np.isfinite(shown).all(axis=1)]
        arrow = 0.06 * float(np.ptp(shown, axis=0).max()) if len(shown) else 1.0
        for xy, colour, name in ((orig, "tab:blue", "original"),
                                 (edited, "tab:red",
                                  "edited" if orig is not None else "poses")):
            if xy is None:
                continue
            ax.plot(*xy.T, color=colour, lw=1.0, label=name)
            _arrowheads(ax, xy, colour, every, three_d, size=arrow)
        ax.plot(*np.zeros(dims), "k+", ms=10, label="mean")
        names = [f"PC{i + 1} ({100 * e:.0f}%)" for i, e in enumerate(explained)]
        ax.set_xlabel(names[0])
        ax.set_ylabel(names[1])
        if three_d:
            ax.set_zlabel(names[2])
        else:
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        ax.set_title(title or "pose space (standardised, detrended; roots' phi, r left "
                     "out)", fontsize=10)


class PlotPoses(Node):
    """Plot pose components over time: edited (black) over original (blue), with the
    anticipation windows, landmarks and end tangents, and held frames (Figure 7-7),
    explained by the legend and a caption under the figure."""

    version = 2
    inputs = (Input("poses", Poses, "poses to plot (edited)"),
              Input("original", Poses, "the unedited poses, drawn underneath",
                    optional=True))
    outputs = ()
    params = (
        PLOT_PATH_PARAM,
        Param("components", "json", None, "pose labels or feature names, one panel each "
              "(default: the edited ones, else all but phi and r; only those that move; "
              "at most 8)",
              nullable=True),
        Param("title", "str", "", "figure title"),
    )

    def compute(self, ctx, poses, original=None):
        try:
            plot_poses(ctx.params["path"], poses, original, ctx.params["components"],
                       ctx.params["title"])
        except NodegraphError as e:
            raise ctx.error(str(e)) from None
        return {}


class PlotPoseSpace(Node):
    """Plot the pose trajectory on its first 2 or 3 principal axes before (blue) and
    after (red) an edit, arrowheads showing the direction of time (Figure 7-8)."""

    version = 1
    inputs = (Input("poses", Poses, "poses to plot (edited)"),
              Input("original", Poses, "the unedited poses; their eigenmodel sets the "
                    "axes", optional=True))
    outputs = ()
    params = (
        PLOT_PATH_PARAM,
        Param("dims", "int", 2, "principal axes shown (2 or 3)", min=2, max=3),
        Param("title", "str", "", "figure title (default: says what the axes are)"),
    )

    def compute(self, ctx, poses, original=None):
        try:
            plot_pose_space(ctx.params["path"], poses, original, ctx.params["dims"],
                            ctx.params["title"])
        except NodegraphError as e:
            raise ctx.error(str(e)) from None
        return {}
