"""A Rerun blueprint for calvin-tool MCAP recordings: cameras, state plots, language, 3D transforms.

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
                rrb.Spatial3DView(name="TCP and blocks", origin="/tf"),
                rrb.TextLogView(name="language", origin="/language"),
            ),
            column_shares=[1, 2, 1.3],
        ),
        collapse_panels=True,
    )


if __name__ == "__main__":
    blueprint().save("calvin", sys.argv[1] if len(sys.argv) > 1 else "calvin.rbl")
