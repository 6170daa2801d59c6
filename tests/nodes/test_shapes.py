"""ReadShapesSVG: key shapes drawn in SVG -> a sparse Tracks, and its refusals."""

from __future__ import annotations

import numpy as np
import pytest

import nodegraph as ng
from nodegraph.errors import NodegraphError
from nodegraph.io import datafiles
from nodegraph.nodes.shapes import (ShapeFileError, parse_path_data, parse_transform,
                                    read_key_shapes, read_svg_shapes)

SVG = ('<?xml version="1.0" encoding="UTF-8"?>\n'
       '<svg xmlns="http://www.w3.org/2000/svg" {size}>\n{body}\n</svg>\n')


def write_svg(path, body, size='width="320" height="180"'):
    path.write_text(SVG.format(size=size, body=body))
    return str(path)


TORSO = '<polygon id="torso" data-layer="3" points="100,40 140,40 140,110 100,110"/>'
ARM = '<path id="arm" data-layer="4" d="M 140 45 l 40 10 v 10 H 140 z"/>'
LEG = '<polyline id="leg" points="105 110, 120 110 120 170 105 170 105 110"/>'


def test_one_file_gives_polygons_at_its_frame_only(tmp_path):
    path = write_svg(tmp_path / "key.svg", "\n".join([TORSO, ARM, LEG]))
    tracks = read_key_shapes(path, frame=11, frames=range(1, 21))
    assert tracks.image_size == (320, 180)
    assert list(tracks.frames) == list(range(1, 21))
    assert tracks.features == ["torso", "arm", "leg"]
    i = tracks.index_of(11)
    np.testing.assert_array_equal(tracks.polygons["torso"][i],
                                  [[100, 40], [140, 40], [140, 110], [100, 110]])
    # relative and absolute segments, closing vertex not repeated
    np.testing.assert_array_equal(tracks.polygons["arm"][i],
                                  [[140, 45], [180, 55], [180, 65], [140, 65]])
    # a polyline that returns to its start: the repeated vertex is dropped
    np.testing.assert_array_equal(tracks.polygons["leg"][i],
                                  [[105, 110], [120, 110], [120, 170], [105, 170]])
    others = np.delete(np.arange(20), i)
    assert np.isnan(tracks.polygons["torso"][others]).all()
    assert tracks.layers["torso"][0] == 3 and tracks.layers["arm"][5] == 4
    assert (tracks.layers["leg"] == 0).all()
    # the default frame range is the key frame alone
    assert list(read_key_shapes(path, frame=11).frames) == [11]


def test_a_pattern_of_key_files_and_the_sparse_tracks_file_round_trip(tmp_path):
    write_svg(tmp_path / "roto.0011.svg", TORSO)
    moved = TORSO.replace("100,40", "104,44").replace('data-layer="3"', 'data-layer="5"')
    write_svg(tmp_path / "roto.0051.svg", moved)
    tracks = read_key_shapes(str(tmp_path / "roto.####.svg"))
    assert list(tracks.frames) == list(range(11, 52))
    assert tracks.visible("torso").nonzero()[0].tolist() == [0, 40]
    np.testing.assert_array_equal(tracks.polygons["torso"][40][0], [104, 44])
    # a layer is held from its key frame to the next
    assert tracks.layers["torso"][39] == 3 and tracks.layers["torso"][40] == 5
    only = read_key_shapes(str(tmp_path / "roto.####.svg"), key_frames=[51])
    assert list(only.frames) == [51]
    out = tmp_path / "keys.tracks.json"
    datafiles.write_tracks(str(out), tracks)
    back = datafiles.read_tracks(str(out))
    np.testing.assert_array_equal(back.polygons["torso"], tracks.polygons["torso"])


def test_transforms_of_groups_and_shapes_are_applied(tmp_path):
    body = ('<g transform="translate(10, 20)"><g transform="scale(2)">'
            '<polygon id="p" points="0,0 10,0 10,5" transform="rotate(90 5 0)"/>'
            '</g></g>')
    v = read_svg_shapes(write_svg(tmp_path / "t.svg", body)).vertices["p"]
    # rotate about (5, 0): (0,0)->(5,-5), (10,0)->(5,5), (10,5)->(0,5); then x2, +(10,20)
    np.testing.assert_allclose(v, [[20, 10], [20, 30], [10, 30]], atol=1e-12)
    np.testing.assert_allclose(parse_transform("matrix(1 2 3 4 5 6)"),
                               [[1, 3, 5], [2, 4, 6], [0, 0, 1]])


def test_viewbox_sets_the_plate_size_and_undrawn_content_is_skipped(tmp_path):
    body = ('<defs><polygon id="hidden" points="0,0 1,0 1,1"/></defs>'
            '<image href="frame.png" width="960" height="540"/>' + TORSO)
    ks = read_svg_shapes(write_svg(tmp_path / "v.svg", body,
                                   size='width="100%" viewBox="0 0 960 540"'))
    assert ks.image_size == (960, 540) and list(ks.vertices) == ["torso"]


@pytest.mark.parametrize("body, message", [
    ('<path id="arm" d="M0 0 C 10 0 10 10 0 10 Z"/>', r"id='arm'.*curved segment 'C'"),
    ('<path id="arm" d="M0 0 L5 0 l0 5 q 1 1 2 2"/>', r"id='arm'.*curved segment 'q'"),
    ('<polygon points="0,0 5,0 5,5"/>', r"line 3: <polygon> has no id"),
    (TORSO + "\n" + TORSO, r"line 4: <polygon id='torso'>: a second shape with this id "
                           r"\(the first is on line 3\)"),
    ('<polygon id="head" points="0,0 5,0"/>', r"id='head'.*2 vertices.*at least 3"),
    ('<path id="arm" d="M0 0 L5 0 L5 5 M9 9 L10 10 L9 10"/>', r"more than one subpath"),
])
def test_malformed_shapes_are_one_error_naming_file_and_id(tmp_path, body, message):
    path = write_svg(tmp_path / "bad.svg", body)
    with pytest.raises(ShapeFileError, match=r"bad\.svg.*" + message):
        read_svg_shapes(path)


def test_vertex_count_differing_between_key_frames_is_refused(tmp_path):
    write_svg(tmp_path / "k.0001.svg", TORSO)
    write_svg(tmp_path / "k.0009.svg", '<polygon id="torso" points="0,0 9,0 9,9"/>')
    with pytest.raises(ShapeFileError, match=r"k\.0009\.svg: id 'torso' has 3 vertices at "
                                             r"frame 9 but 4 in .*k\.0001\.svg"):
        read_key_shapes(str(tmp_path / "k.####.svg"))


def test_doctype_with_entities_is_refused_plain_doctype_is_read(tmp_path):
    bomb = tmp_path / "bomb.svg"
    bomb.write_text('<?xml version="1.0"?>\n<!DOCTYPE svg [<!ENTITY a "aaaaaaaaaa">]>\n'
                    '<svg xmlns="http://www.w3.org/2000/svg" width="9" height="9">'
                    '<polygon id="p" points="0,0 1,0 &a;"/></svg>')
    with pytest.raises(ShapeFileError, match=r"bomb\.svg line 2: a DOCTYPE with an "
                                             r"internal subset"):
        read_svg_shapes(str(bomb))
    plain = tmp_path / "ai.svg"
    plain.write_text('<?xml version="1.0"?>\n<!DOCTYPE svg PUBLIC "-//W3C//DTD SVG 1.1//EN"'
                     ' "http://www.w3.org/Graphics/SVG/1.1/DTD/svg11.dtd">\n'
                     '<svg xmlns="http://www.w3.org/2000/svg" width="9" height="9">'
                     '<polygon id="p" points="0,0 1,0 1,1"/></svg>')
    assert list(read_svg_shapes(str(plain)).vertices) == ["p"]


def test_other_refusals(tmp_path):
    with pytest.raises(ShapeFileError, match=r"nope\.svg: no such file"):
        read_svg_shapes(str(tmp_path / "nope.svg"))
    (tmp_path / "x.svg").write_text("<svg><unclosed></svg>")
    with pytest.raises(ShapeFileError, match="not well-formed"):
        read_svg_shapes(str(tmp_path / "x.svg"))
    p = write_svg(tmp_path / "mm.svg", TORSO, size='width="10mm" height="5mm"')
    with pytest.raises(ShapeFileError, match="needs a viewBox or a width in pixels"):
        read_svg_shapes(p)
    p = write_svg(tmp_path / "one.svg", TORSO)
    with pytest.raises(ShapeFileError, match="give 'frame'"):
        read_key_shapes(p)
    with pytest.raises(ShapeFileError, match=r"key frame 30 is outside the frames 1-20"):
        read_key_shapes(p, frame=30, frames=range(1, 21))
    with pytest.raises(ValueError, match="does not start with a move-to"):
        parse_path_data("L 1 1 2 2")


def test_the_node_in_a_graph_and_its_cli_error(tmp_path):
    write_svg(tmp_path / "key.svg", TORSO + ARM)
    g = ng.Graph()
    g.add("ReadShapesSVG", id="keys", path=str(tmp_path / "key.svg"), frame=5,
          frames="1-10")
    tracks = g.evaluate("keys", "tracks")
    assert tracks.n_frames == 10 and tracks.visible("arm").sum() == 1
    write_svg(tmp_path / "bad.svg", '<path id="arm" d="M0 0 A 5 5 0 0 1 9 9 Z"/>')
    g2 = ng.Graph()
    g2.add("ReadShapesSVG", id="keys", path=str(tmp_path / "bad.svg"), frame=5)
    with pytest.raises(NodegraphError, match=r"keys.*bad\.svg line 3: <path id='arm'>: "
                                             r"curved segment 'A'"):
        g2.evaluate("keys", "tracks")
