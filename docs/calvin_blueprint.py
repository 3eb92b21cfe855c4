"""Open calvin-tool MCAP recordings in Rerun with our layout: cameras, state plots, language, the 3D
scene (a `.mcap` opened bare shows a small 3D view and an empty plot first).

    python docs/calvin_blueprint.py OUT/mcap/training/episode_0000070_0000149.mcap   # the viewer, laid out
    python docs/calvin_blueprint.py EPISODE.mcap [MORE.mcap ...] --rrd episode.rrd   # one file to open or share
    python docs/calvin_blueprint.py calvin.rbl      # the blueprint alone: rerun episode.rrd calvin.rbl

Needs rerun-sdk (`pip install rerun-sdk`; tests/run.sh puts it in .venv). The MCAP is read by
Rerun's own MCAP importer (`rr.log_file_from_path`), as `rerun FILE.mcap` reads it; the blueprint
is sent for the application id `calvin`, the one `rerun mcap convert --application-id calvin` gives.
"""

import argparse
import sys

import rerun as rr
import rerun.blueprint as rrb


def blueprint():
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name="static camera", origin="/rgb_static"),
                rrb.Spatial2DView(name="gripper camera", origin="/rgb_gripper"),
                rrb.Spatial2DView(name="static depth", origin="/depth_static"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="robot_obs (RO)", origin="/robot_obs/position"),
                rrb.TimeSeriesView(name="scene_obs (SO)", origin="/scene_obs/position"),
                rrb.TimeSeriesView(name="rel_actions", origin="/rel_actions/position"),
            ),
            rrb.Vertical(
                # the whole tree under world: blocks, TCP marker and path, both camera frustums
                # looking at the table from the static camera's side, 1 m away (that camera
                # itself sits 3.9 m back; the view without a blueprint frames it too)
                rrb.Spatial3DView(
                    name="3D: blocks, TCP path, cameras",
                    origin="/",
                    eye_controls=rrb.EyeControls3D(
                        position=[1.0, -0.8, 1.2], look_target=[0.0, -0.05, 0.45], eye_up=[0, 0, 1]
                    ),
                ),
                rrb.TextLogView(name="language", origin="/language"),
            ),
            column_shares=[1, 1.6, 1.8],
        ),
        collapse_panels=True,
    )


def main(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*", help="our .mcap files (one recording), or one .rbl to write the blueprint to")
    ap.add_argument("--rrd", help="write the recording and the layout into this .rrd instead of opening the viewer")
    a = ap.parse_args(argv)
    if len(a.files) <= 1 and (not a.files or a.files[0].endswith(".rbl")):
        blueprint().save("calvin", a.files[0] if a.files else "calvin.rbl")
        return 0
    if not all(f.endswith(".mcap") for f in a.files):
        ap.error("give .mcap files (calvin-tool convert --to mcap writes them), or one .rbl")
    rr.init("calvin")
    if a.rrd:
        rr.save(a.rrd, default_blueprint=blueprint())
    else:
        rr.spawn(default_blueprint=blueprint())
    rr.log_file_from_path(a.files)
    rr.disconnect()
    if a.rrd:
        print(f"wrote {a.rrd}: open it with `rerun {a.rrd}`")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
