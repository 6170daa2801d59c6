"""Tracks, skeleton, pivots and poses files: exact round trips and every refusal."""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

import numpy as np
import pytest

from nodegraph.errors import DataFileError
from nodegraph.graph.types import (FeatureRef, Joint, PivotPair, Pivots, Poses, Skeleton,
                                   Tracks, Tree)
from nodegraph.io import datafiles
from nodegraph.nodes.pose import pose_labels

AWKWARD = [0.1, 1 / 3, 1e-300, -0.0, 123456789.123456789, 2.0**-1074, -7.25e17]


def bits_equal(a, b) -> bool:
    """Equal as float64 bit patterns, NaNs anywhere counted equal (JSON null)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        return False
    na, nb = np.isnan(a), np.isnan(b)
    return bool((na == nb).all() and (a[~na].view(np.int64) == b[~nb].view(np.int64)).all())


@pytest.fixture
def tracks():
    frames = np.array([1001, 1002, 1003, 1005])
    rng = np.random.default_rng(3)
    torso = rng.normal(500, 100, (4, 5, 2))
    torso[0, 0] = AWKWARD[:2]
    torso[1, 1] = AWKWARD[2:4]
    torso[2, 3] = np.nan              # a lost vertex
    arm = rng.normal(300, 50, (4, 4, 2))
    arm[3] = np.nan                   # not visible at 1005
    ghost = np.full((4, 3, 2), np.nan)  # never visible
    return Tracks(frames=frames, image_size=(1920, 1080),
                  polygons={"torso": torso, "arm": arm, "ghost": ghost},
                  layers={"torso": 3.0, "arm": [1.0, 2.5, 1.0, 1 / 3], "ghost": 0.0})


@pytest.fixture
def skeleton():
    sq = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    feats = {"torso": FeatureRef(sq + 100.1, layer=3), "thigh_l": FeatureRef(sq + 1 / 3, 2),
             "shin_l": FeatureRef(sq * 0.7, 1.5), "ball": FeatureRef(sq - 50, 0)}
    joints = (Joint("torso", "thigh_l", [105.0, 110.1], [105.2, 110.0], [104.8, 110.2], 0.93),
              Joint("thigh_l", "shin_l", [5.0, 1 / 3], quality=float("nan")))
    return Skeleton(trees=(Tree("torso", joints), Tree("ball", ())), features=feats,
                    frame1=1001, image_size=(640, 480))


@pytest.fixture
def pivots():
    pairs = (PivotPair("thigh_l", "torso", [105.0, 1 / 3], r1=0.1, r2=0.2, outside=0.0,
                       quality=0.93, estimates=[[1.0, 2.0], [np.nan, np.nan], [3.5, 1e-9]],
                       weights=[0.5, np.nan, 0.25], angles=[0.1, -0.2, 3.0],
                       reliable=True, note=""),
             PivotPair("torso", "thigh_l", [np.nan, np.nan], quality=0.0, reliable=False,
                       note="too little rotation"))
    return Pivots(pairs=pairs, method="motion_field", frames=[1001, 1002, 1003])


def _poses(skeleton, retimed):
    labels = pose_labels(skeleton)
    rng = np.random.default_rng(5)
    vals = rng.normal(0, 1, (5, len(labels)))
    vals[0, :len(AWKWARD)] = AWKWARD
    vals[1, 2] = np.nan
    frames = np.arange(1001, 1006)
    times = frames + np.array([0.0, 0.1, 1 / 3, 0.5, 0.75]) if retimed else None
    return Poses(values=vals, labels=labels, skeleton=skeleton, frames=frames, times=times)


# ------------------------------------------------------------------------ round trips

def test_tracks_round_trip_is_exact(tmp_path, tracks):
    path = str(tmp_path / "a.tracks.json")
    datafiles.write_tracks(path, tracks)
    back = datafiles.read_tracks(path)
    assert back.features == tracks.features
    assert np.array_equal(back.frames, tracks.frames)
    assert back.image_size == tracks.image_size
    for f in tracks.features:
        assert bits_equal(back.polygons[f], tracks.polygons[f]), f
        assert bits_equal(back.layers[f], tracks.layers[f]), f
    doc = json.loads(Path(path).read_text())
    assert doc["features"]["torso"]["layer"] == 3             # one number when constant
    assert len(doc["features"]["arm"]["layer"]) == 4          # one per frame otherwise
    assert doc["features"]["arm"]["polygons"][3] is None       # not visible
    assert doc["features"]["torso"]["polygons"][2][3] == [None, None]   # lost vertex
    # stable: writing again gives the same bytes
    text = Path(path).read_text()
    datafiles.write_tracks(path, back)
    assert Path(path).read_text() == text


def test_skeleton_round_trip_is_exact(tmp_path, skeleton):
    path = str(tmp_path / "a.skeleton.json")
    datafiles.write_skeleton(path, skeleton)
    back = datafiles.read_skeleton(path)
    assert back.frame1 == 1001 and back.image_size == (640, 480)
    assert [t.root for t in back.trees] == ["torso", "ball"]
    for t0, t1 in zip(skeleton.trees, back.trees):
        for j0, j1 in zip(t0.joints, t1.joints):
            assert (j0.parent, j0.child) == (j1.parent, j1.child)
            for k in ("pivot", "pivot_parent", "pivot_child", "quality"):
                assert bits_equal(getattr(j0, k), getattr(j1, k)), k
    for f, ref in skeleton.features.items():
        assert bits_equal(back.features[f].reference, ref.reference)
        assert back.features[f].layer == ref.layer
    assert back.content_hash() == skeleton.content_hash()


def test_skeleton_without_frame1_and_image_size_is_accepted(tmp_path, skeleton):
    doc = datafiles.skeleton_to_json(skeleton)
    del doc["frame1"], doc["image_size"]
    sk = datafiles.skeleton_from_json(doc, "x.skeleton.json")
    assert sk.frame1 == 1 and sk.image_size == (0, 0)


def test_pivots_round_trip_is_exact(tmp_path, pivots):
    path = str(tmp_path / "a.pivots.json")
    datafiles.write_pivots(path, pivots)
    back = datafiles.read_pivots(path)
    assert back.method == "motion_field"
    assert np.array_equal(back.frames, pivots.frames)
    assert back.content_hash() == pivots.content_hash()
    doc = json.loads(Path(path).read_text())
    assert set(doc["pairs"][0]) >= {"feature", "about", "pivot", "r1", "r2", "outside",
                                    "quality", "estimates", "weights", "angles",
                                    "reliable", "note"}


@pytest.mark.parametrize("retimed", [False, True])
def test_poses_round_trip_is_exact(tmp_path, skeleton, retimed):
    poses = _poses(skeleton, retimed)
    sk_path = str(tmp_path / "a.skeleton.json")
    path = str(tmp_path / "a.poses.csv")
    datafiles.write_skeleton(sk_path, skeleton)
    datafiles.write_poses(path, poses)
    header = Path(path).read_text().splitlines()[0].strip().split(",")
    assert header[0] == "frame"
    assert (header[1] == "source_time") == retimed
    back = datafiles.read_poses(path, sk_path)
    assert back.labels == poses.labels
    assert bits_equal(back.values, poses.values)
    assert np.array_equal(back.frames, poses.frames)
    assert bits_equal(back.times, poses.times)
    assert back.retimed == retimed


# ------------------------------------------------------------------------ refusals

def _tracks_error(tmp_path, doc, *needles):
    path = tmp_path / "bad.tracks.json"
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    with pytest.raises(DataFileError) as e:
        datafiles.read_tracks(str(path))
    msg = str(e.value)
    assert str(path) in msg
    for n in needles:
        assert n in msg, (n, msg)
    return msg


def _tracks_doc(tracks):
    return datafiles.tracks_to_json(tracks)


def test_tracks_not_json(tmp_path):
    _tracks_error(tmp_path, "{not json", "not JSON", "line 1")


def test_tracks_nan_literal_is_not_json(tmp_path, tracks):
    text = json.dumps(_tracks_doc(tracks)).replace("null", "NaN", 1)
    _tracks_error(tmp_path, text, "not JSON")


def test_tracks_wrong_format_and_newer_version(tmp_path, tracks):
    doc = _tracks_doc(tracks)
    _tracks_error(tmp_path, {**doc, "format": "nodegraph.poses"}, "format", "nodegraph.tracks")
    _tracks_error(tmp_path, {**doc, "version": 2}, "version 2 is newer")


def test_tracks_polygon_with_two_vertices(tmp_path, tracks):
    doc = _tracks_doc(tracks)
    doc["features"]["arm"]["polygons"][1] = [[0, 0], [1, 1]]
    _tracks_error(tmp_path, doc, "'arm'", "frame 1002", "at least 3 vertices")


def test_tracks_vertex_count_changes(tmp_path, tracks):
    doc = _tracks_doc(tracks)
    doc["features"]["torso"]["polygons"][2].append([1.0, 2.0])
    _tracks_error(tmp_path, doc, "'torso'", "frame 1003", "6 vertices", "5 at frame 1001")


def test_tracks_non_numeric_coordinates(tmp_path, tracks):
    doc = _tracks_doc(tracks)
    doc["features"]["arm"]["polygons"][0][2] = ["12", 3.0]
    _tracks_error(tmp_path, doc, "'arm'", "frame 1001", "vertex 2", "non-numeric")
    doc = _tracks_doc(tracks)
    doc["features"]["arm"]["polygons"][0][1] = [None, 3.0]
    _tracks_error(tmp_path, doc, "'arm'", "frame 1001", "vertex 1")
    doc = _tracks_doc(tracks)
    doc["features"]["arm"]["polygons"][0][1] = [True, 3.0]
    _tracks_error(tmp_path, doc, "'arm'", "frame 1001", "vertex 1")


@pytest.mark.parametrize("frames, needle", [([1001, 1003, 1002, 1005], "frame 1002 is out of order"),
                                            ([1001, 1002, 1002, 1005], "frame 1002 is duplicated"),
                                            ([1001, 1002, 1003.5, 1005], "not an integer")])
def test_tracks_frames_out_of_order_or_duplicated(tmp_path, tracks, frames, needle):
    doc = _tracks_doc(tracks)
    doc["frames"] = frames
    _tracks_error(tmp_path, doc, needle)


def test_tracks_layer_list_of_wrong_length(tmp_path, tracks):
    doc = _tracks_doc(tracks)
    doc["features"]["arm"]["layer"] = [1, 2]
    _tracks_error(tmp_path, doc, "'arm'", "2 values for 4 frames")
    doc["features"]["arm"]["layer"] = [1, 2, "x", 4]
    _tracks_error(tmp_path, doc, "'arm'", "frame 1003", "layer")


def test_tracks_polygon_count_and_image_size(tmp_path, tracks):
    doc = _tracks_doc(tracks)
    doc["features"]["torso"]["polygons"].pop()
    _tracks_error(tmp_path, doc, "'torso'", "3 polygons for 4 frames")
    doc = _tracks_doc(tracks)
    doc["image_size"] = [1920]
    _tracks_error(tmp_path, doc, "image_size")


def test_missing_file(tmp_path, skeleton):
    with pytest.raises(DataFileError, match="no such tracks file"):
        datafiles.read_tracks(str(tmp_path / "none.tracks.json"))
    with pytest.raises(DataFileError, match=r"none\.poses\.csv: no such poses file"):
        datafiles.read_poses(str(tmp_path / "none.poses.csv"), skeleton)


def _skeleton_error(tmp_path, doc, *needles):
    path = tmp_path / "bad.skeleton.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(DataFileError) as e:
        datafiles.read_skeleton(str(path))
    for n in (str(path), *needles):
        assert n in str(e.value), (n, str(e.value))


def test_skeleton_unknown_feature_in_joint(tmp_path, skeleton):
    doc = datafiles.skeleton_to_json(skeleton)
    doc["trees"][0]["joints"][1]["child"] = "foot_r"
    _skeleton_error(tmp_path, doc, "unknown feature 'foot_r'")


def test_skeleton_not_a_forest(tmp_path, skeleton):
    doc = datafiles.skeleton_to_json(skeleton)
    j = copy.deepcopy(doc["trees"][0]["joints"][0])
    j["parent"], j["child"] = "shin_l", "torso"          # back to the root: a cycle
    doc["trees"][0]["joints"].append(j)
    _skeleton_error(tmp_path, doc, "not a forest")
    doc = datafiles.skeleton_to_json(skeleton)
    j = copy.deepcopy(doc["trees"][0]["joints"][1])
    j["parent"] = "torso"                                # shin_l gets two parents
    doc["trees"][0]["joints"].append(j)
    _skeleton_error(tmp_path, doc, "'shin_l'", "not a forest")
    doc = datafiles.skeleton_to_json(skeleton)
    doc["trees"][1]["joints"] = [copy.deepcopy(doc["trees"][0]["joints"][0])]
    doc["trees"][1]["joints"][0]["child"] = "shin_l"     # shin_l in two trees
    _skeleton_error(tmp_path, doc, "'shin_l'")


def test_skeleton_feature_in_no_tree_and_bad_reference(tmp_path, skeleton):
    doc = datafiles.skeleton_to_json(skeleton)
    doc["trees"].pop()                                   # 'ball' belongs to no tree
    _skeleton_error(tmp_path, doc, "'ball'", "no tree")
    doc = datafiles.skeleton_to_json(skeleton)
    doc["features"]["ball"]["reference"] = [[0, 0], [1, 1]]
    _skeleton_error(tmp_path, doc, "'ball'", "at least 3 vertices")
    doc = datafiles.skeleton_to_json(skeleton)
    doc["trees"][0]["joints"][0]["pivot"] = ["a", 1]
    _skeleton_error(tmp_path, doc, "'torso' -> 'thigh_l'", "pivot", "non-numeric")


def test_pivots_errors(tmp_path, pivots):
    doc = datafiles.pivots_to_json(pivots)
    doc["pairs"][0]["quality"] = "high"
    path = tmp_path / "bad.pivots.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(DataFileError, match=r"pair 'thigh_l' about 'torso'.*quality"):
        datafiles.read_pivots(str(path))
    doc = datafiles.pivots_to_json(pivots)
    doc["version"] = 9
    path.write_text(json.dumps(doc))
    with pytest.raises(DataFileError, match="newer"):
        datafiles.read_pivots(str(path))


def _poses_error(tmp_path, skeleton, text, *needles):
    path = tmp_path / "bad.poses.csv"
    path.write_text(text)
    with pytest.raises(DataFileError) as e:
        datafiles.read_poses(str(path), skeleton)
    for n in (str(path), *needles):
        assert n in str(e.value), (n, str(e.value))


def test_poses_header_must_match_skeleton_labels(tmp_path, skeleton):
    good = datafiles.poses_to_csv(_poses(skeleton, False))
    lines = good.splitlines()
    swapped = lines[0].replace("torso.r,torso.theta", "torso.theta,torso.r")
    _poses_error(tmp_path, skeleton, "\n".join([swapped] + lines[1:]),
                 "'torso.theta'", "expects 'torso.r'")
    short = ",".join(lines[0].split(",")[:-1])
    _poses_error(tmp_path, skeleton, short + "\n", "lacks")
    _poses_error(tmp_path, skeleton, "time," + lines[0][6:] + "\n", "first column must be 'frame'")
    _poses_error(tmp_path, skeleton, "", "empty")


def test_poses_ragged_rows_bad_values_and_frame_order(tmp_path, skeleton):
    lines = datafiles.poses_to_csv(_poses(skeleton, False)).splitlines()
    ragged = lines[:2] + [lines[2].rsplit(",", 1)[0]] + lines[3:]
    _poses_error(tmp_path, skeleton, "\n".join(ragged), "line 3", "frame 1002", "values")
    bad = lines[:3] + [lines[3].replace(lines[3].split(",")[2], "abc", 1)] + lines[4:]
    _poses_error(tmp_path, skeleton, "\n".join(bad), "frame 1003", "'torso.r'", "not a number")
    dup = lines[:3] + [lines[2]] + lines[3:]
    _poses_error(tmp_path, skeleton, "\n".join(dup), "frame 1002 is duplicated")
    cut = lines[:2] + [lines[2].replace("1002", "x1002", 1)]
    _poses_error(tmp_path, skeleton, "\n".join(cut), "line 3", "not an integer")


def test_poses_source_time_must_be_finite(tmp_path, skeleton):
    lines = datafiles.poses_to_csv(_poses(skeleton, True)).splitlines()
    cells = lines[3].split(",")
    cells[1] = "nan"
    bad = lines[:3] + [",".join(cells)] + lines[4:]
    _poses_error(tmp_path, skeleton, "\n".join(bad), "line 4", "frame 1003",
                 "source_time 'nan'")


def test_poses_need_the_skeleton_file(tmp_path, skeleton):
    path = tmp_path / "p.poses.csv"
    datafiles.write_poses(str(path), _poses(skeleton, False))
    with pytest.raises(DataFileError, match="no such skeleton file"):
        datafiles.read_poses(str(path), str(tmp_path / "none.skeleton.json"))


# ------------------------------------------------------------------------ atomicity

def test_failed_write_leaves_no_file_and_no_temporary(tmp_path, tracks, monkeypatch):
    target = tmp_path / "t.tracks.json"
    target.write_text("old")

    def crash(src, dst):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(DataFileError, match="t.tracks.json.*disk full"):
        datafiles.write_tracks(str(target), tracks)
    assert target.read_text() == "old"
    assert sorted(os.listdir(tmp_path)) == ["t.tracks.json"]


def test_infinite_coordinates_are_refused_on_write(tmp_path, tracks):
    poly = np.array(tracks.polygons["arm"])
    poly[0, 0, 0] = np.inf
    bad = tracks.replace(polygons={**tracks.polygons, "arm": poly})
    with pytest.raises(DataFileError, match="'arm' frame 1001"):
        datafiles.write_tracks(str(tmp_path / "x.tracks.json"), bad)
    assert not (tmp_path / "x.tracks.json").exists()


def test_skeleton_names_that_are_not_strings(tmp_path, skeleton):
    # a list where a feature name belongs: an error naming the tree/joint, no traceback
    doc = datafiles.skeleton_to_json(skeleton)
    doc["trees"][0]["root"] = ["torso"]
    _skeleton_error(tmp_path, doc, "tree 0", "root ['torso']")
    doc = datafiles.skeleton_to_json(skeleton)
    doc["trees"][0]["joints"][0]["parent"] = ["torso"]
    _skeleton_error(tmp_path, doc, "unknown feature ['torso']", "parent")
    doc = datafiles.skeleton_to_json(skeleton)
    doc["trees"][0]["joints"][0]["child"] = {"name": "thigh_l"}
    _skeleton_error(tmp_path, doc, "child")


def test_overflowing_coordinates_are_refused_on_read(tmp_path, tracks):
    text = datafiles._dumps(datafiles.tracks_to_json(tracks))
    doc = json.loads(text)
    doc["features"]["arm"]["polygons"][0][0][0] = "INF"
    path = tmp_path / "inf.tracks.json"
    path.write_text(json.dumps(doc).replace('"INF"', "1e400"))
    with pytest.raises(DataFileError, match=r"'arm' frame 1001 vertex 0: infinite"):
        datafiles.read_tracks(str(path))


def test_pivots_per_interval_lists_must_agree(tmp_path, pivots):
    doc = datafiles.pivots_to_json(pivots)
    doc["pairs"][0]["weights"] = doc["pairs"][0]["weights"][:2]
    path = tmp_path / "bad.pivots.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(DataFileError, match=r"'thigh_l' about 'torso'.*2 weights for 3 "
                                            "estimates"):
        datafiles.read_pivots(str(path))
