"""Write sim/foxglove-layout.json, the Foxglove layout of a qpsfly flight (live or logged).

Built with foxglove-sdk's layout types (``foxglove.layouts``), so the file follows the
format that SDK's Foxglove accepts. Panels: the 3D path (the vehicle's /tf and
/vehicle/pose over the /terrain/grid DSM), the flown and commanded path seen from above,
the rotor speeds against the block maxima, the tracking error, the mission events and the
/log lines. ``tests/test_live_view.py`` checks that every topic it names is in a real SITL
log. Run from the repository root: ``python tools/foxglove_layout.py``.
"""

from __future__ import annotations

import json
from pathlib import Path

import foxglove.layouts as fl

OUT = Path(__file__).resolve().parent.parent / "sim" / "foxglove-layout.json"


def layout() -> fl.Layout:
    """The layout: 3D path and top view on the left, rotors, tracking, events on the right."""
    three_d = fl.ThreeDeePanel(
        title="3D path",
        config=fl.ThreeDeeConfig(
            follow_tf="base_link",
            fixed_frame="world",
            follow_mode="follow-position",
            topics={
                "/vehicle/pose": fl.BaseRendererPoseTopicSettings(visible=True, type="arrow"),
                "/terrain/grid": fl.BaseRendererGridTopicSettings(
                    visible=True, color_mode="colormap", color_field="elevation",
                    color_map="turbo", elevation_field="elevation"),
            },
        ),
    )
    top_view = fl.PlotPanel(
        title="path from above (ENU m)",
        config=fl.PlotConfig(
            x_axis_val="custom",
            paths=[
                fl.PlotSeries(value="/vehicle/state.position_m[1]",
                              x_value_path="/vehicle/state.position_m[0]", label="flown"),
                fl.PlotSeries(value="/setpoint/state.position_m[1]",
                              x_value_path="/setpoint/state.position_m[0]", label="reference",
                              line_style="dashed"),
            ],
        ),
    )
    rotors = fl.PlotPanel(
        title="rotor speeds (rad/s)",
        config=fl.PlotConfig(paths=[
            *(fl.PlotSeries(value=f"/actuators/rotor_speeds.speeds_rad_s[{k}]",
                            label=f"rotor {k + 1}") for k in range(4)),
            fl.PlotSeries(value="/safety/extrema.max_rotor_speed_rad_s", label="block max",
                          line_style="dashed"),
        ]),
    )
    tracking = fl.PlotPanel(
        title="tracking error (m)",
        config=fl.PlotConfig(paths=[
            fl.PlotSeries(value="/control/tracking_error.norm_m", label="|p - p_ref|"),
            fl.PlotSeries(value="/safety/extrema.max_tracking_error_m", label="block max",
                          line_style="dashed"),
        ]),
    )
    events = fl.RawMessagesPanel(title="mission events",
                                 config=fl.RawMessagesConfig(topic_path="/mission/events"))
    log = fl.LogPanel(title="log", config=fl.LogConfig(topic_to_render="/log"))
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=2, content=three_d),
            fl.SplitItem(proportion=1, content=top_view),
        ])),
        fl.SplitItem(proportion=2, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(content=rotors),
            fl.SplitItem(content=tracking),
            fl.SplitItem(content=fl.SplitContainer(direction="row", items=[
                fl.SplitItem(content=events), fl.SplitItem(content=log)])),
        ])),
    ]))


def main() -> None:
    OUT.write_text(json.dumps(json.loads(layout().to_json()), indent=2) + "\n")
    print(f"wrote {OUT.name}")


if __name__ == "__main__":
    main()
