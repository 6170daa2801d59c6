"""Small graph-building helpers for the chains every analysis starts with.

::

    import nodegraph as ng
    from nodegraph.recipes import add_doll_analysis

    g = ng.Graph()
    scene = g.add("SyntheticScene", scene="walker")
    ids = add_doll_analysis(g, scene)          # pivots -> structure -> fit
    poses = g.evaluate(ids["fit"], "poses")

    # a hand-held plate: tracked in the stabilised space, the tracks put back
    ids = add_stabilised_tracking(g, "plate", "keys")
    tracks = g.evaluate(ids["tracks"], "tracks")
"""

from __future__ import annotations


def add_doll_analysis(graph, source: str, port: str = "tracks", pivots: str = "pivots",
                      structure: str = "structure", fit: str = "fit",
                      **params) -> dict[str, str]:
    """Add EstimatePivots -> RecoverStructure -> FitPose fed by ``source.port`` (Tracks).

    The three nodes get the ids ``pivots``, ``structure`` and ``fit`` (override with
    the keyword arguments of those names); their params go in ``params_pivots``,
    ``params_structure`` and ``params_fit``, e.g.
    ``add_doll_analysis(g, "scene", params_fit={"method": "nelder_mead"})``.
    Returns ``{"pivots": id, "structure": id, "fit": id}``.
    """
    p = graph.add("EstimatePivots", id=pivots, **params.get("params_pivots", {}))
    s = graph.add("RecoverStructure", id=structure, **params.get("params_structure", {}))
    f = graph.add("FitPose", id=fit, **params.get("params_fit", {}))
    graph.connect(source, port, p, "tracks")
    graph.connect(source, port, s, "tracks")
    graph.connect(p, "pivots", s, "pivots")
    graph.connect(source, port, f, "tracks")
    graph.connect(s, "skeleton", f, "skeleton")
    return {"pivots": p, "structure": s, "fit": f}


def add_stabilisation(graph, plate: str, tracks: str, plate_port: str = "frames",
                      tracks_port: str = "tracks", camera: str = "camera",
                      stabilise: str = "stabilise", stabilised: str = "stabilised_tracks",
                      **params) -> dict[str, str]:
    """Bring a hand-held plate and its polygons into the camera's stabilised space:
    EstimateCamera of ``plate.plate_port`` with ``tracks.tracks_port`` masking the
    subject (key shapes or tracks: robust weights in the frames they say nothing
    about), Stabilise of the plate and TransformTracks of the polygons.  The nodes get
    the ids ``camera``, ``stabilise`` and ``stabilised``; EstimateCamera's params go in
    ``params_camera``.  Returns ``{"camera": id, "stabilise": id, "tracks": id}``."""
    cam = graph.add("EstimateCamera", id=camera, **params.get("params_camera", {}))
    graph.connect(plate, plate_port, cam, "plate")
    graph.connect(tracks, tracks_port, cam, "tracks")
    st = graph.add("Stabilise", id=stabilise)
    graph.connect(plate, plate_port, st, "frames")
    graph.connect(cam, "camera", st, "camera")
    tt = graph.add("TransformTracks", id=stabilised)
    graph.connect(tracks, tracks_port, tt, "tracks")
    graph.connect(cam, "camera", tt, "camera")
    return {"camera": cam, "stabilise": st, "tracks": tt}


def add_stabilised_tracking(graph, plate: str, keys: str, plate_port: str = "frames",
                            keys_port: str = "tracks", prefix: str = "",
                            **params) -> dict[str, str]:
    """Track the parts of a hand-held plate in the camera's stabilised space.

    TrackFeatures assumes a still background (its clean plate is a temporal median, and
    pixels matching it do not pull a part), so on a moving camera: the plate and the
    key shapes ``keys.keys_port`` stabilised (:func:`add_stabilisation`, the keys
    masking the subject at their frames), TrackFeatures there, and TransformTracks
    ``invert`` putting the tracks back on the plate.  Node ids: ``camera``,
    ``stabilise``, ``stabilised_keys``, ``track``, ``plate_tracks``, each after
    ``prefix``; params in ``params_camera`` and ``params_track``.  Returns those ids
    by role (``camera``, ``stabilise``, ``keys``, ``track``, ``tracks``: the tracks
    on the plate; ``track``'s own are in the stabilised space, where the doll
    analysis and Retexture run as on a locked-off plate, graphs/walker_handheld.json).
    """
    st = add_stabilisation(graph, plate, keys, plate_port, keys_port, prefix + "camera",
                           prefix + "stabilise", prefix + "stabilised_keys", **params)
    tr = graph.add("TrackFeatures", id=prefix + "track", **params.get("params_track", {}))
    graph.connect(st["stabilise"], "frames", tr, "plate")
    graph.connect(st["tracks"], "tracks", tr, "keys")
    back = graph.add("TransformTracks", id=prefix + "plate_tracks", invert=True)
    graph.connect(tr, "tracks", back, "tracks")
    graph.connect(st["camera"], "camera", back, "camera")
    return {"camera": st["camera"], "stabilise": st["stabilise"], "keys": st["tracks"],
            "track": tr, "tracks": back}
