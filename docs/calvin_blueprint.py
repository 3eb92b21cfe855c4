"""A Rerun blueprint for calvin-tool MCAP recordings: cameras, state plots, language, the 3D scene.

    python docs/calvin_blueprint.py calvin.rbl      # then: rerun episode.rrd calvin.rbl

Uses rerun-sdk's blueprint API only (no recording is logged). The application id must match the one
given to `rerun mcap convert --application-id calvin`.
"""

import sys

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


if __name__ == "__main__":
    blueprint().save("calvin", sys.argv[1] if len(sys.argv) > 1 else "calvin.rbl")
