"""PlotPoses (Figure 7-7) and PlotPoseSpace (Figure 7-8) on hand-built poses."""

import numpy as np
import pytest

from nodegraph.errors import NodegraphError
from nodegraph.graph.types import FeatureRef, Joint, Poses, Skeleton, Tree
from nodegraph.nodes.anticipate import anticipate_poses
from nodegraph.nodes.exaggerate import exaggerate_poses
from nodegraph.nodes.plots import (PlotPoses, PlotPoseSpace, default_plot_components,
                                   plot_pose_space, plot_poses, pose_space_projection)
from nodegraph.nodes.pose import pose_labels

from .pose_fixtures import Ctx


def poses_for_plots(n=150, seed=1):
    sq = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    feats = {n_: FeatureRef(sq + off) for n_, off in
             [("body", (100, 100)), ("beater", (100, 80)), ("weight", (100, 60))]}
    joints = (Joint("body", "beater", [105, 100]), Joint("beater", "weight", [105, 80]))
    skel = Skeleton((Tree("body", joints),), feats, frame1=1001, image_size=(320, 240))
    labels = pose_labels(skel)
    t = np.arange(n, dtype=np.float64)
    rng = np.random.default_rng(seed)
    vals = np.zeros((n, len(labels)))
    vals[:, labels.index("body.s")] = 1.0 + 0.01 * np.sin(2 * np.pi * t / 50)
    vals[:, labels.index("beater.theta")] = 0.6 * np.cos(2 * np.pi * t / 50)
    vals[:, labels.index("weight.theta")] = 0.2 * np.sin(2 * np.pi * t / 50) + \
        0.01 * rng.standard_normal(n)
    vals[:, labels.index("body.theta")] = 0.01 * rng.standard_normal(n)
    return Poses(vals, labels, skel, frames=np.arange(1001, 1001 + n))


def _is_png(path):
    with open(path, "rb") as f:
        return f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_plot_poses_marks_anticipation_and_writes_png_and_svg(tmp_path):
    poses = poses_for_plots()
    out = anticipate_poses(poses, ["beater"], pause=0.1, skew=0.6, catch_up=0.8,
                           emphasis=8.0)
    assert default_plot_components(out) == ["beater.theta"]
    assert "body.phi" not in default_plot_components(poses)
    # nothing edited: every component but the root's phi and r, in pose order
    assert default_plot_components(poses) == ["body.theta", "body.s", "beater.theta",
                                              "weight.theta"]
    png = tmp_path / "antic.png"
    plot_poses(str(png), out, poses)
    assert _is_png(png) and png.stat().st_size > 10_000
    svg = tmp_path / "antic.svg"
    PlotPoses().compute(Ctx(PlotPoses, path=str(svg), components=["beater", "weight"]),
                        poses=out, original=poses)
    text = svg.read_text()
    assert text.lstrip().startswith("<?xml") and "L5" in text
    with pytest.raises(NodegraphError, match="must end in"):
        PlotPoses().compute(Ctx(PlotPoses, path=str(tmp_path / "x.jpg")), poses=out)
    # and in a graph it is refused when the node is added, before anything runs
    import nodegraph as ng
    for node in ("PlotPoses", "PlotPoseSpace", "PlotPivots"):
        with pytest.raises(NodegraphError, match=r"param 'path'.*x\.jpg.*must end in"):
            ng.Graph().add(node, path=str(tmp_path / "x.jpg"))
    with pytest.raises(NodegraphError, match="unknown pose component"):
        PlotPoses().compute(Ctx(PlotPoses, path=str(png), components=["arm"]), poses=out)
    # a folder that cannot be made (a file is in the way): an error naming the path,
    # and no temporary left behind
    (tmp_path / "file").write_text("")
    with pytest.raises(NodegraphError, match=r"file/x\.png \(plot\): cannot write"):
        PlotPoses().compute(Ctx(PlotPoses, path=str(tmp_path / "file" / "x.png")),
                            poses=out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["antic.png", "antic.svg", "file"]


def test_plot_poses_shades_held_frames(tmp_path):
    poses = poses_for_plots()
    out = exaggerate_poses(poses, 2.0, holds=[{"feature": "weight", "frames": "1020-1030"}])
    assert "weight.theta" in default_plot_components(out)
    path = tmp_path / "held.png"
    plot_poses(str(path), out, poses)
    assert _is_png(path)
    # the held span is drawn (its legend entry), and only on held components (the
    # weight and its ancestors' theta and s; never the root's translation)
    held, free = tmp_path / "held.svg", tmp_path / "free.svg"
    plot_poses(str(held), out, poses, components=["weight"])
    plot_poses(str(free), out, poses, components=["body.r"])
    assert "held" in held.read_text() and "held" not in free.read_text()


def test_pose_space_projection_doubles_the_principal_coordinates(tmp_path):
    poses = poses_for_plots()
    out = exaggerate_poses(poses, 2.0, variance_kept=0.9)
    modes = out.annotations["exaggeration"]["modes"]
    edited, orig, explained = pose_space_projection(out, poses, dims=3)
    assert edited.shape == orig.shape == (150, 3)
    assert explained[0] > explained[1] > explained[2] > 0
    np.testing.assert_allclose(orig.mean(axis=0), 0, atol=1e-9)      # mean at the origin
    np.testing.assert_allclose(edited[:, :modes], 2 * orig[:, :modes], atol=1e-9)
    np.testing.assert_allclose(edited[:, modes:], orig[:, modes:], atol=1e-9)
    for dims in (2, 3):
        path = tmp_path / f"space{dims}.png"
        PlotPoseSpace().compute(Ctx(PlotPoseSpace, path=str(path), dims=dims),
                                poses=out, original=poses)
        assert _is_png(path)
    plot_pose_space(str(tmp_path / "alone.svg"), poses)           # no original: own axes
    assert (tmp_path / "alone.svg").stat().st_size > 0


def test_a_plot_that_fails_while_drawing_leaves_no_figure_open(tmp_path):
    import matplotlib.pyplot as plt

    poses = poses_for_plots()
    # a window record without its "last" frame: drawing fails after the figure is made
    bad = poses.replace(annotations={"anticipation": {
        "beater.theta": {"windows": [{"first": 1010}]}}})
    before = plt.get_fignums()
    with pytest.raises(KeyError):
        plot_poses(str(tmp_path / "bad.png"), bad)
    assert plt.get_fignums() == before
    assert not (tmp_path / "bad.png").exists()
    plot_pose_space(str(tmp_path / "ok.png"), poses)
    assert plt.get_fignums() == before and _is_png(tmp_path / "ok.png")


def test_default_panels_leave_out_components_that_never_move():
    poses = poses_for_plots()
    vals = poses.values.copy()
    still = poses.labels.index("body.theta")
    vals[:, still] = 8.6e-16 * np.sin(np.arange(len(vals)))      # float noise only
    vals[:, poses.labels.index("body.s")] = 1.0 + 3.6e-15 * np.cos(np.arange(len(vals)))
    quiet = poses.replace(values=vals)
    assert default_plot_components(quiet) == ["beater.theta", "weight.theta"]
    # a still component that the edit moved is shown (the original alone is still)
    moved = vals.copy()
    moved[:, still] = 0.05 * np.sin(np.arange(len(vals)) / 9.0)
    assert "body.theta" in default_plot_components(quiet, quiet.replace(values=moved))
    # nothing moves at all: the panels are shown rather than none
    flat = poses.replace(values=np.where(np.isfinite(vals), 0.0, vals) + [0, 0, 0, 1, 0, 0])
    assert default_plot_components(flat) == ["body.theta", "body.s", "beater.theta",
                                             "weight.theta"]
    # and a named still component is drawn when asked for
    assert resolve(quiet, ["body.theta"]) == ["body.theta"]


def resolve(poses, names):
    from nodegraph.nodes.anticipate import resolve_components
    return resolve_components(poses, names)


def test_the_marks_are_explained_in_the_legend_and_a_caption(tmp_path):
    from nodegraph.nodes.plots import pose_plot_caption
    poses = poses_for_plots()
    out = anticipate_poses(poses, ["beater"])
    svg = tmp_path / "a.svg"
    plot_poses(str(svg), out, poses)
    text = svg.read_text()
    for entry in ("window: hard acceleration", "working interval: edited, tau to L5",
                  "window left alone", "landmarks L1-L5", "slope leaving L4",
                  "slope matched at L5", "L2 end of", "L3 deepest point of the recoil"):
        assert entry.replace(" ", "") in text.replace(" ", "").replace("\n", ""), entry
    caption = pose_plot_caption(out, ["beater.theta"])
    for mark in ("L1", "L2", "L3", "L4", "L5", "tau", "working interval", "Hatched"):
        assert mark in caption
    assert pose_plot_caption(poses, ["beater.theta"]) == ""      # nothing to explain
    held = exaggerate_poses(poses, 2.0, holds=[{"feature": "weight", "frames": "1020-1030"}])
    assert "Grey: frames Exaggerate holds" in pose_plot_caption(held, ["weight.theta"])
    png = tmp_path / "a.png"
    plot_poses(str(png), out, poses)
    assert _is_png(png)
