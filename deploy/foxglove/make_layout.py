"""Write the Foxglove layout of vdse (``vdse-layout.json`` beside this file) with foxglove-sdk's layout types.

    python deploy/foxglove/make_layout.py [--vehicle-id ego] [--out FILE]

Tabs: "states" (vx, vy, yaw rate, beta, each with the truth when the source sends it, and the IMU's yaw
rate), "friction" (per wheel mu with ``mu_lo_*``/``mu_hi_*`` when the mu messages carry them, the valid
flag and the truth), "forces" (RLS F_x and loads), "health" (stage liveliness, counters, diagnostics).
Paths use the channels of `vdse view` and of the MCAP files (``/vdse/<id>/<topic>.<field>``);
tests/test_view.py checks that every path names a field of its channel's schema and that this script
gives the committed file.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

WHEELS = ("fl", "fr", "rl", "rr")
WHEEL_NAMES = {"fl": "front left", "fr": "front right", "rl": "rear left", "rr": "rear right"}
STAGES = ("sensor_sim", "tire_force_rls", "state_ckf", "mu_sp")


def build(vid: str = "ego"):
    """The layout as foxglove.layouts objects."""
    import foxglove.layouts as fl

    def p(topic: str, field: str) -> str:
        return f"/vdse/{vid}/{topic}.{field}"

    def series(topic, field, label, color=None, style=None, step=False):
        return fl.PlotSeries(value=p(topic, field), label=label, color=color, line_style=style,
                             line_interpolation="step" if step else None)

    def plot(title, paths, ylabel=None):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=paths, show_legend=True, legend_display="top",
                                                                y_axis_label=ylabel, is_synced=True))

    def grid(panels, cols=2):
        rows = [panels[i:i + cols] for i in range(0, len(panels), cols)]
        return fl.SplitContainer(direction="column", items=[
            fl.SplitItem(content=fl.SplitContainer(direction="row", items=[fl.SplitItem(content=c) for c in row]))
            for row in rows])

    est, truth, dashed = "#1f77b4", "#d62728", "dashed"
    states = grid([
        plot("vx [m/s]", [series("state", "vx", "estimate", est), series("truth", "true_vx", "truth", truth, dashed)]),
        plot("vy [m/s]", [series("state", "vy", "estimate", est), series("truth", "true_vy", "truth", truth, dashed)]),
        plot("yaw rate [rad/s]", [series("state", "yaw_rate", "estimate", est),
                                  series("truth", "true_yaw_rate", "truth", truth, dashed),
                                  series("sensors", "yaw_rate", "gyro", "#7f7f7f", "dotted")]),
        plot("beta [rad]", [series("state", "beta", "estimate", est),
                            series("truth", "true_beta", "truth", truth, dashed)]),
    ])
    friction = grid([
        plot(f"mu {WHEEL_NAMES[w]}", [
            series("mu", f"mu_{w}", "mu", est),
            series("mu", f"mu_lo_{w}", "90 % low", "#9ecae1", "dotted"),
            series("mu", f"mu_hi_{w}", "90 % high", "#9ecae1", "dotted"),
            series("mu", f"mu_valid_{w}", "valid", "#2ca02c", step=True),
            series("truth", f"true_mu_{w}", "truth", truth, dashed),
        ]) for w in WHEELS])
    forces = grid([
        plot("F_x [N] (RLS)", [series("tire_force", f"fx_{w}", w) for w in WHEELS]),
        plot("F_z [N]", [series("tire_force", f"fz_{w}", w) for w in WHEELS]),
        plot("F_x truth [N]", [series("truth", f"true_fx_{w}", w, style=dashed) for w in WHEELS]),
        plot("slip ratio", [series("state", f"slip_{w}", w) for w in WHEELS]),
    ])
    health = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=fl.StateTransitionsPanel(title="stages alive", config=fl.StateTransitionsConfig(
            paths=[fl.StateTransitionsSeries(value=p("health", f"alive.{s}"), label=s) for s in STAGES]))),
        fl.SplitItem(content=fl.SplitContainer(direction="row", items=[
            fl.SplitItem(content=plot("lost (real time)", [series("health", f"lost.{s}", s) for s in STAGES[1:]])),
            fl.SplitItem(content=plot("rejected", [series("health", f"rejected.{s}", s) for s in STAGES])),
            fl.SplitItem(content=plot("processed", [series("health", f"processed.{s}", s) for s in STAGES[1:]])),
        ])),
        fl.SplitItem(content=fl.SplitContainer(direction="row", items=[
            fl.SplitItem(content=fl.RawMessagesPanel(title="liveliness changes",
                                                     config=fl.RawMessagesConfig(topic_path=f"/vdse/{vid}/alive"))),
            fl.SplitItem(content=fl.RawMessagesPanel(title="diagnostics", config=fl.RawMessagesConfig(
                topic_path=f"/vdse/{vid}/diagnostics"))),
        ])),
    ])
    return fl.Layout(content=fl.TabContainer(tabs=[
        fl.TabItem(title="states", content=states), fl.TabItem(title="friction", content=friction),
        fl.TabItem(title="forces", content=forces), fl.TabItem(title="health", content=health)]))


def layout_json(vid: str = "ego") -> str:
    """The layout file's text (indented JSON, one final newline)."""
    import json
    return json.dumps(json.loads(build(vid).to_json()), indent=1) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicle-id", default="ego")
    ap.add_argument("--out", default=str(HERE / "vdse-layout.json"))
    a = ap.parse_args()
    Path(a.out).write_text(layout_json(a.vehicle_id))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
