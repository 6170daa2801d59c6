"""Build the example graphs in this folder with the Python API.

    python graphs/build_examples.py            # rewrite every example graph
    python graphs/build_examples.py NAME ...   # only these (file names without .json)

The graph files are what users run; this script is how they were made, so a change of
node params or versions can be applied to all of them at once.  The walker's holds
are derived from the synthetic truth: the frames where a foot is planted.
"""

import math
import os
import sys

import numpy as np

import nodegraph as ng
from nodegraph.graph.framelist import format_frame_list, parse_frame_list
from nodegraph.nodes.pose import forward_kinematics
from nodegraph.nodes.retexture import Retexture, background_dilate
from nodegraph.recipes import add_doll_analysis, add_stabilisation

HERE = os.path.dirname(os.path.abspath(__file__))


def planted_frames(poses, feature, speed=0.5):
    """Frames where the foot neither arrives nor leaves by ``speed`` px or more."""
    poly = forward_kinematics(poses.skeleton, poses.values, poses.labels)[feature]
    step = np.linalg.norm(np.diff(poly, axis=0), axis=2).max(axis=1)   # px per frame
    still = (np.r_[0.0, step] < speed) & (np.r_[step, 0.0] < speed)
    return poses.frames[still]


def runs(frames):
    return [r for r in format_frame_list(frames).split(",") if "-" in r]  # drop lone frames


def walker_holds(speed=0.5):
    """Hold each foot of the synthetic walker (100 frames) while it is planted."""
    g = ng.Graph()
    scene = g.add("SyntheticScene", id="scene", scene="walker", length=100, seed=0)
    truth = g.evaluate(scene, "truth_poses")
    holds = []
    for foot in ("foot_l", "foot_r"):
        for r in runs(planted_frames(truth, foot, speed)):
            holds.append({"feature": foot, "frames": r})
    holds.sort(key=lambda h: parse_frame_list(h["frames"])[0])
    return holds


def analysis(g, scene, length=100, **params):
    """The synthetic ``scene`` (more SyntheticScene ``params`` if given), its doll
    analysis and clean plate."""
    sc = g.add("SyntheticScene", id="scene", scene=scene, length=length, **params)
    fit = add_doll_analysis(g, sc)["fit"]
    bg = g.add("BackgroundPlate", id="background")
    g.connect(sc, "frames", bg, "plate")
    g.connect(sc, "tracks", bg, "tracks")
    return sc, fit, bg


def add_retexture(g, plate, tracks, poses, bg):
    """A Retexture of ``plate``'s frames with ``tracks``' tracks, the edited ``poses``
    and the clean plate ``bg``."""
    rt = g.add("Retexture", id="retexture")
    g.connect(plate, "frames", rt, "plate")
    g.connect(tracks, "tracks", rt, "tracks")
    g.connect(poses, "poses", rt, "poses")
    g.connect(bg, "image", rt, "background")
    return rt


def retexture(g, name, sc, poses, bg, tracks=None):
    """add_retexture (tracks: ``sc``'s unless given) written out, with an overlay."""
    rt = add_retexture(g, sc, tracks or sc, poses, bg)
    w = g.add("WriteImages", id="write", path=f"out/{name}/{name}.####.exr", compression="zip",
              preview=f"out/{name}/preview/{name}.####.png")
    g.connect(rt, "frames", w, "frames")
    # the edited polygons drawn over the re-textured frames, for checking by eye
    tt = g.add("PoseToTracks", id="edited_tracks")
    g.connect(poses, "poses", tt, "poses")
    ov = g.add("OverlayTracks", id="overlay", labels=False, thickness=1)
    g.connect(rt, "frames", ov, "frames")
    g.connect(tt, "tracks", ov, "tracks")
    # previews only: the overlay is for looking at, not for compositing
    wo = g.add("WriteImages", id="write_overlay",
               path=f"out/{name}/overlay/{name}_overlay.####.png")
    g.connect(ov, "frames", wo, "frames")


def metronome_anticipate():
    g = ng.Graph()
    sc, fit, bg = analysis(g, "metronome")
    an = g.add("Anticipate", id="anticipate", components=["beater"], accel_threshold=0.5,
               min_frames=3, pause=0.0, skew=0.6, catch_up=0.85, emphasis=8.0)
    g.connect(fit, "poses", an, "poses")
    retexture(g, "metronome_anticipate", sc, an, bg)
    # what the analysis found and what the edit did, beside the frames
    ws = g.add("WriteSkeleton", id="write_skeleton",
               path="out/metronome_anticipate/metronome.skeleton.json")
    g.connect("structure", "skeleton", ws, "skeleton")
    wp = g.add("WritePoses", id="write_poses",
               path="out/metronome_anticipate/anticipated.poses.csv")
    g.connect(an, "poses", wp, "poses")
    plot_against(g, "PlotPoses", an, (fit, "poses"), id="plot_poses",
                 path="out/metronome_anticipate/beater.png", components=["beater"],
                 title="METRONOME beater angle: fitted (blue), anticipated (black)")
    return g


def walker_exaggerate():
    g = ng.Graph()
    sc, fit, bg = analysis(g, "walker")
    ex = g.add("Exaggerate", id="exaggerate", factor=2.0, holds=walker_holds())
    g.connect(fit, "poses", ex, "poses")
    retexture(g, "walker_exaggerate", sc, ex, bg)
    return g


#: the hand-held camera of walker_handheld: 20 px sway, 2 degrees roll, 3% zoom
HANDHELD = {"amplitude": 20, "roll": 2, "zoom": 3, "seed": 0}


def handheld(g, scene="walker", length=100, width=960, height=540, shake=HANDHELD):
    """A shaken synthetic plate brought into the stabilised space: the camera estimated
    from the background (the subject's tracks masked), the plate and tracks moved into
    the reference frame's space, where the doll analysis runs as on a locked-off plate."""
    sc = g.add("SyntheticScene", id="scene", scene=scene, length=length, width=width,
               height=height, camera_shake=shake)
    ids = add_stabilisation(g, sc, sc)
    cam, st, tt = ids["camera"], ids["stabilise"], ids["tracks"]
    fit = add_doll_analysis(g, tt)["fit"]
    bg = g.add("BackgroundPlate", id="background")
    g.connect(st, "frames", bg, "plate")
    g.connect(tt, "tracks", bg, "tracks")
    return sc, cam, st, tt, fit, bg


def walker_handheld():
    """walker_exaggerate on a hand-held plate: analysis and edit in the stabilised space,
    then the camera put back (Stabilise invert) for the compositor."""
    g = ng.Graph()
    sc, cam, st, tt, fit, bg = handheld(g)
    ex = g.add("Exaggerate", id="exaggerate", factor=2.0, holds=walker_holds())
    g.connect(fit, "poses", ex, "poses")
    rt = add_retexture(g, st, tt, ex, bg)
    back = g.add("Stabilise", id="unstabilise", invert=True)
    g.connect(rt, "frames", back, "frames")
    g.connect(cam, "camera", back, "camera")
    # Retexture renders the display window of the stabilised space; beyond it the
    # plate's own pixels fill the frame
    g.connect(sc, "frames", back, "fill")
    name = "walker_handheld"
    w = g.add("WriteImages", id="write", path=f"out/{name}/{name}.####.exr", compression="zip",
              preview=f"out/{name}/preview/{name}.####.png")
    g.connect(back, "frames", w, "frames")
    wc = g.add("WriteCamera", id="write_camera", path=f"out/{name}/{name}.camera.json")
    g.connect(cam, "camera", wc, "camera")
    return g


def contraption_spin():
    g = ng.Graph()
    sc, fit, bg = analysis(g, "contraption")
    ov = g.add("OverridePose", id="spin", component="pink",
               keys=[[1001, 0.0], [1050, 2 * math.pi]])
    g.connect(fit, "poses", ov, "poses")
    retexture(g, "contraption_spin", sc, ov, bg)
    return g


def walker_futurist():
    g = ng.Graph()
    sc = g.add("SyntheticScene", id="scene", scene="walker", length=100)
    bg = g.add("BackgroundPlate", id="background")
    g.connect(sc, "frames", bg, "plate")
    g.connect(sc, "tracks", bg, "tracks")
    tm = g.add("TimeMap", id="salience", mode="salience", frames="1-8")
    g.connect(sc, "tracks", tm, "tracks")
    fc = g.add("FuturistComposite", id="futurist", instants=8)
    g.connect(sc, "frames", fc, "plate")
    g.connect(sc, "tracks", fc, "tracks")
    g.connect(tm, "timemap", fc, "timemap")
    g.connect(bg, "image", fc, "background")
    for ext in ("exr", "png"):
        w = g.add("WriteImage", id=f"write_{ext}", path=f"out/walker_futurist/walker_futurist.{ext}")
        g.connect(fc, "image", w, "image")
    # Figure 7-14 right: the salience-driven T(t) over every frame, against the identity
    full = g.add("TimeMap", id="salience_all_frames", mode="salience")
    g.connect(sc, "tracks", full, "tracks")
    plot = g.add("PlotTimeMap", id="plot_timemap", path="out/walker_futurist/timemap.png",
                 title="WALKER: salience-driven T(t) (blue), identity (red)")
    g.connect(full, "timemap", plot, "timemap")
    return g


def plot_against(g, node_type, edited, original, **params):
    """A plot sink of ``edited`` poses drawn over ``original`` = (node, port) poses."""
    plot = g.add(node_type, **params)
    g.connect(edited, "poses", plot, "poses")
    g.connect(original[0], original[1], plot, "original")
    return plot


def edited_overlay(g, scene, poses, name):
    """The edited polygons (and the true skeleton) drawn over the synthetic plate."""
    tr = g.add("PoseToTracks", id="to_tracks")
    g.connect(poses, "poses", tr, "poses")
    ov = g.add("OverlayTracks", id="overlay")
    g.connect(scene, "frames", ov, "frames")
    g.connect(tr, "tracks", ov, "tracks")
    g.connect(scene, "truth_skeleton", ov, "skeleton")
    wi = g.add("WriteImages", id="write_overlay", path=f"out/{name}/overlay/overlay.####.png")
    g.connect(ov, "frames", wi, "frames")


def metronome_anticipate_poses():
    g = ng.Graph()
    scene = g.add("SyntheticScene", id="scene", scene="metronome", length=100, seed=0)
    ant = g.add("Anticipate", id="anticipate", components=["beater"])
    g.connect(scene, "truth_poses", ant, "poses")
    w = g.add("WritePoses", id="write_poses", path="out/metronome_anticipate_poses/anticipated.poses.csv")
    g.connect(ant, "poses", w, "poses")
    truth = (scene, "truth_poses")
    plot_against(g, "PlotPoses", ant, truth, id="plot_poses",
                 path="out/metronome_anticipate_poses/beater.png",
                 title="METRONOME beater angle: original (blue), anticipated (black)")
    cart = g.add("CartoonFilter", id="cartoon", components=["beater"], amount=1.0, sigma=3.0)
    g.connect(scene, "truth_poses", cart, "poses")
    plot_against(g, "PlotPoses", cart, truth, id="plot_cartoon",
                 path="out/metronome_anticipate_poses/beater_cartoon_filter.png",
                 components=["beater"], title="the same through CartoonFilter "
                 "(Wang et al. 2006, A = 1, sigma = 3), for comparison")
    edited_overlay(g, scene, ant, "metronome_anticipate_poses")
    return g


def walker_exaggerate_poses():
    g = ng.Graph()
    scene = g.add("SyntheticScene", id="scene", scene="walker", length=100, seed=0)
    holds = walker_holds()
    ex = g.add("Exaggerate", id="exaggerate", factor=2.0, variance_kept=0.9, holds=holds)
    g.connect(scene, "truth_poses", ex, "poses")
    w = g.add("WritePoses", id="write_poses", path="out/walker_exaggerate_poses/exaggerated.poses.csv")
    g.connect(ex, "poses", w, "poses")
    truth = (scene, "truth_poses")
    plot_against(g, "PlotPoses", ex, truth, id="plot_legs",
                 path="out/walker_exaggerate_poses/legs.png",
                 components=["thigh_l", "shin_l", "foot_l", "thigh_r", "shin_r", "foot_r"],
                 title="WALKER legs: original (blue), exaggerated x2 (black), held frames grey")
    plot_against(g, "PlotPoses", ex, truth, id="plot_upper",
                 path="out/walker_exaggerate_poses/upper_body.png",
                 components=["torso.theta", "head", "upper_arm_l", "forearm_l", "upper_arm_r",
                             "forearm_r"],
                 title="WALKER torso, head and arms: original (blue), exaggerated x2 (black)")
    for dims in (2, 3):
        plot_against(g, "PlotPoseSpace", ex, truth, id=f"plot_space_{dims}d", dims=dims,
                     path=f"out/walker_exaggerate_poses/pose_space_{dims}d.png")
    edited_overlay(g, scene, ex, "walker_exaggerate_poses")
    return g


def metronome():
    g = ng.Graph()
    s = g.add("SyntheticScene", id="scene", scene="metronome", length=100)
    w = g.add("WriteImages", id="write_plate", path="out/metronome/plate.####.exr")
    t = g.add("WriteTracks", id="write_tracks", path="out/metronome/metronome.tracks.json")
    g.connect(s, "frames", w, "frames")
    g.connect(s, "tracks", t, "tracks")
    return g


def jumping_jacks():
    """The real shot: video and a rough roto at two key frames -> tracks -> doll ->
    the lost part-frames filled by the doll's fit -> exaggerated x1.5 -> re-textured
    plate, with overlays of the tracks and the edit."""
    g = ng.Graph()
    name = "jumping_jacks"
    v = g.add("ReadVideo", id="plate", path="../data/jumping_jacks/jumping_jacks.mp4")
    k = g.add("ReadTracks", id="keys", path="../data/jumping_jacks/jumping_jacks.keys.tracks.json")
    t = g.add("TrackFeatures", id="track")
    g.connect(v, "frames", t, "plate")
    g.connect(k, "tracks", t, "keys")
    wt = g.add("WriteTracks", id="write_tracks", path=f"out/{name}/{name}.tracks.json")
    g.connect(t, "tracks", wt, "tracks")
    doll = add_doll_analysis(g, t)
    st, fit = doll["structure"], doll["fit"]
    ws = g.add("WriteSkeleton", id="write_skeleton", path=f"out/{name}/{name}.skeleton.json")
    g.connect(st, "skeleton", ws, "skeleton")
    # the part-frames the tracker lost (a forearm overhead, far from both keys' poses;
    # the right shin after the last key) placed by the doll's fit, the rest as
    # tracked: with them lost, Retexture held them on their parents by interpolation,
    # and a guess off the limb left the limb behind beside its moved copy (legs doubled
    # at 75 and 80, arms at 64)
    fl = g.add("RefineTracks", id="fill_lost", replace="lost")
    g.connect(v, "frames", fl, "plate")
    g.connect(t, "tracks", fl, "tracks")
    g.connect(st, "skeleton", fl, "skeleton")
    g.connect(k, "tracks", fl, "keys")
    wf = g.add("WriteTracks", id="write_filled_tracks",
               path=f"out/{name}/{name}.filled.tracks.json")
    g.connect(fl, "tracks", wf, "tracks")
    # (the doll from the tracker's own tracks; the poses from the filled ones)
    g.disconnect(fit, "tracks")
    g.connect(fl, "tracks", fit, "tracks")
    # the polygons the edit moves (tracked, and filled where lost) and the recovered
    # doll over the plate
    ot = g.add("OverlayTracks", id="overlay_tracks", labels=False, thickness=1)
    g.connect(v, "frames", ot, "frames")
    g.connect(fl, "tracks", ot, "tracks")
    g.connect("structure", "skeleton", ot, "skeleton")
    wo = g.add("WriteImages", id="write_overlay_tracks",
               path=f"out/{name}/tracks/{name}_tracks.####.png")
    g.connect(ot, "frames", wo, "frames")
    ex = g.add("Exaggerate", id="exaggerate", factor=1.5)
    g.connect(fit, "poses", ex, "poses")
    # rough roto: the subject's rims lie outside its polygons, within Retexture's reach
    # of them; the clean plate leaves that band out, as Retexture's own plate would
    # (a rim left in it is keyed as background: the head's ghost at 5 and 80)
    rd = Retexture.defaults()
    bg = g.add("BackgroundPlate", id="background",
               dilate=background_dilate(rd["mode"], rd["dilate"], rd["reach"]))
    g.connect(v, "frames", bg, "plate")
    g.connect(fl, "tracks", bg, "tracks")
    retexture(g, name, v, ex, bg, tracks=fl)
    # the roto leaves the neck and the top of the chest out, where the clean plate is a
    # ghost of the shirt: as the exaggerated parts move apart, a gap there showed that
    # ghost (a pale band under the chin at 66, torn collars at 21 and 45); stretched,
    # it is the subject's own skin and shirt.  About twice Retexture's time, so only here.
    g.set("retexture", stretch_joints=True)
    # the plate is motion-blurred (a forearm's swing smears it over 10-15 px): solved
    # over one pixel, its blur keyed as solid arm, and the arms moved across the chest
    # carried pale rims of the sky they were blurred over (frames 60 and 80).  The
    # camera's shutter is not known: half the frame interval, the usual 180 degrees
    g.set("retexture", motion_blur=0.5)
    return g


EXAMPLES = ("metronome", "metronome_anticipate", "walker_exaggerate", "contraption_spin",
            "walker_futurist", "metronome_anticipate_poses", "walker_exaggerate_poses",
            "walker_handheld", "jumping_jacks")


def main(names):
    for name in names or EXAMPLES:
        if name not in EXAMPLES:
            sys.exit(f"unknown example {name!r}; known: {', '.join(EXAMPLES)}")
        path = globals()[name]().save(os.path.join(HERE, f"{name}.json"))
        print("saved", path)


if __name__ == "__main__":
    main(sys.argv[1:])
