"""Tracks files: the optional per-feature confidence list, and sparse key files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nodegraph.errors import DataFileError
from nodegraph.graph.types import Tracks
from nodegraph.io import datafiles

KEYS = Path(__file__).resolve().parents[2] / "data" / "jumping_jacks" / \
    "jumping_jacks.keys.tracks.json"


def _tracks(confidence):
    rng = np.random.default_rng(4)
    polys = rng.random((5, 4, 2)) * 100
    polys[2] = np.nan
    return Tracks(frames=np.arange(11, 16), image_size=(320, 180),
                  polygons={"a": polys, "b": polys + 1}, layers={"a": 1, "b": 2},
                  confidence=confidence)


def test_confidence_round_trips_bit_exact(tmp_path):
    rng = np.random.default_rng(7)
    conf = rng.random(5)
    conf[2] = np.nan
    conf[0], conf[4] = 0.0, 1.0
    tracks = _tracks({"a": conf})
    path = tmp_path / "t.tracks.json"
    datafiles.write_tracks(str(path), tracks)
    doc = json.loads(path.read_text())
    assert doc["features"]["a"]["confidence"][2] is None
    assert "confidence" not in doc["features"]["b"]      # not scored: no entry
    back = datafiles.read_tracks(str(path))
    assert set(back.confidence) == {"a"}
    assert back.confidence["a"].tobytes() == conf.tobytes()   # NaN included
    assert back.content_hash() == tracks.content_hash()


@pytest.mark.parametrize("value, message", [
    ([0.5, 0.5, None, 0.5], r"feature 'a': \"confidence\" has 4 values for 5 frames"),
    ([0.5, 1.5, None, 0.5, 0.5], r"feature 'a' frame 12: confidence 1.5 is not"),
    ([0.5, -0.1, None, 0.5, 0.5], r"feature 'a' frame 12: confidence -0.1 is not"),
    ([0.5, 0.5, None, "high", 0.5], r"feature 'a' frame 14: confidence 'high'"),
    ([True, 0.5, None, 0.5, 0.5], r"feature 'a' frame 11: confidence True"),
    (0.9, r"feature 'a': \"confidence\" must be a list"),
])
def test_malformed_confidence_is_refused_naming_feature_and_frame(tmp_path, value,
                                                                  message):
    doc = datafiles.tracks_to_json(_tracks({}))
    doc["features"]["a"]["confidence"] = value
    path = tmp_path / "bad.tracks.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(DataFileError, match=r"bad\.tracks\.json: " + message):
        datafiles.read_tracks(str(path))


def test_writing_confidence_outside_0_1_is_refused(tmp_path):
    with pytest.raises(DataFileError, match=r"feature 'a' frame 11: confidence 2.0"):
        datafiles.write_tracks(str(tmp_path / "x.tracks.json"),
                               _tracks({"a": np.full(5, 2.0)}))


@pytest.mark.skipif(not KEYS.is_file(), reason="the real key file is absent")
def test_the_sparse_keys_file_of_the_real_shot_reads():
    keys = datafiles.read_tracks(str(KEYS))
    assert keys.n_frames == 81 and keys.image_size == (960, 540)
    assert len(keys.features) == 10
    for name in keys.features:
        assert np.flatnonzero(keys.visible(name)).tolist() == [10, 50], name
    assert keys.layers["upper_arm_l"][0] == 4 and keys.layers["shin_r"][0] == 1
