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


def add_stabilised_tracking(graph, plate: str, keys: str, plate_port: str = "frames",
                            keys_port: str = "tracks", prefix: str = "",
                            **params) -> dict[str, str]:
    """Track the parts of a hand-held plate in the camera's stabilised space.

    TrackFeatures assumes a still background (its clean plate is a temporal median, and
    pixels matching it do not pull a part), so on a moving camera: EstimateCamera of
    ``plate.plate_port`` with the key shapes ``keys.keys_port`` masking the subject at
    their frames (robust weights elsewhere), Stabilise of the plate and TransformTracks
    of the keys into the reference's space, TrackFeatures there, and TransformTracks
    ``invert`` putting the tracks back on the plate.  Node ids: ``camera``,
    ``stabilise``, ``stabilised_keys``, ``track``, ``plate_tracks``, each after
    ``prefix``; params in ``params_camera`` and ``params_track``.  Returns those ids
    by role (``camera``, ``stabilise``, ``keys``, ``track``, ``tracks``: the tracks
    on the plate; ``track``'s own are in the stabilised space, where the doll
    analysis and Retexture run as on a locked-off plate, graphs/walker_handheld.json).
    """
    cam = graph.add("EstimateCamera", id=prefix + "camera", **params.get("params_camera", {}))
    graph.connect(plate, plate_port, cam, "plate")
    graph.connect(keys, keys_port, cam, "tracks")
    st = graph.add("Stabilise", id=prefix + "stabilise")
    graph.connect(plate, plate_port, st, "frames")
    graph.connect(cam, "camera", st, "camera")
    sk = graph.add("TransformTracks", id=prefix + "stabilised_keys")
    graph.connect(keys, keys_port, sk, "tracks")
    graph.connect(cam, "camera", sk, "camera")
    tr = graph.add("TrackFeatures", id=prefix + "track", **params.get("params_track", {}))
    graph.connect(st, "frames", tr, "plate")
    graph.connect(sk, "tracks", tr, "keys")
    back = graph.add("TransformTracks", id=prefix + "plate_tracks", invert=True)
    graph.connect(tr, "tracks", back, "tracks")
    graph.connect(cam, "camera", back, "camera")
    return {"camera": cam, "stabilise": st, "keys": sk, "track": tr, "tracks": back}
