"""The Foxglove layout shipped as `deploy/foxglove-layout.json`, built with the `foxglove-sdk` layout types.

A 3D panel seen from above (2D camera over the `world` frame: `/scene`, `/scene/trail`, `/scene/static`,
`/scene/goal`, `/grid`), a plot of the robot's speed and distances (`/metrics`), and the log panel on `/events`.
`python -m socnav_stream.scene.layout` prints it; `tests/test_scene.py` checks the shipped file is what this produces.
"""

from __future__ import annotations

import json

PLOT = (("speed", "speed (m/s)"), ("goal_distance", "to goal (m)"), ("person_distance", "to nearest person (m)"),
        ("object_distance", "to nearest object (m)"), ("wall_distance", "to nearest wall (m)"))


def foxglove_layout() -> str:
    """The layout as JSON text (needs the `foxglove-sdk` package)."""
    import foxglove.layouts as fl

    three_d = fl.ThreeDeePanel(title="scene (top-down)", config=fl.ThreeDeeConfig(
        camera_state=fl.ThreeDeeCameraState(perspective=False, distance=18.0, phi=0.0, theta_offset=90.0,
                                            target=(0.0, 0.0, 0.0), target_offset=(0.0, 0.0, 0.0),
                                            target_orientation=(0.0, 0.0, 0.0, 1.0), fovy=45.0, near=0.1,
                                            far=1000.0),
        follow_tf="world", fixed_frame="world", follow_mode="follow-none",
        topics={**{t: fl.BaseRendererSceneUpdateTopicSettings(visible=True, show_outlines=True)
                   for t in ("/scene", "/scene/trail", "/scene/static", "/scene/goal")},
                "/grid": fl.BaseRendererGridTopicSettings(visible=True, color_mode="gradient",
                                                          gradient=("#ffffff00", "#303030ff"), min_value=0.0,
                                                          max_value=1.0)},
        layers={"grid": fl.BaseRendererGridLayerSettings(visible=False, frame_id="world", size=20.0,
                                                         divisions=20.0)}))
    plot = fl.PlotPanel(title="speed and distances", config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=f"/metrics.{name}", label=label, enabled=True, timestamp_method="receiveTime")
               for name, label in PLOT],
        show_legend=True, legend_display="floating", is_synced=True, x_axis_val="timestamp"))
    events = fl.LogPanel(title="episode events", config=fl.LogConfig(topic_to_render="/events", min_log_level=1.0))
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d),
        fl.SplitItem(proportion=2, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=1, content=plot), fl.SplitItem(proportion=1, content=events)])),
    ]))
    return json.dumps(json.loads(layout.to_json()), indent=2) + "\n"


if __name__ == "__main__":
    print(foxglove_layout(), end="")
