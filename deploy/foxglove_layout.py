"""The Foxglove layout shipped with the project (``deploy/foxglove_layout.json``), built with
foxglove-sdk's layout model: import it in Foxglove (Layouts > Import) next to a ``run.mcap``
or a live ``swarmsight ground --foxglove`` connection.

Panels: the 3-D scene (fixed frame ``world``: the evaluation truth scene, the agents'
estimates in their ``uav<i>`` frames, the ground's own layout), the first two cameras with
their feature annotations, the team formation error, the mission phase over time, the
per-link wire bytes, and the log. ``python -m deploy.foxglove_layout`` rewrites the file.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

LAYOUT_FILE = Path(__file__).resolve().parent / "foxglove_layout.json"


def build_layout(n_vehicles: int = 3) -> str:
    """The layout as JSON text for ``n_vehicles`` vehicles (ids 0..n-1)."""
    import foxglove.layouts as fl

    scene = {t: fl.BaseRendererSceneUpdateTopicSettings(visible=True)
             for t in ["/eval/truth/scene", "/ground/layout"]
             + [f"/uav{i}/estimates" for i in range(n_vehicles)]}
    topics: dict[str, Any] = dict(scene)
    topics["/eval/truth/poses"] = fl.BaseRendererPosesTopicSettings(visible=True, type="axis")
    three_d = fl.ThreeDeePanel(title="swarm (truth: evaluation only)", config=fl.ThreeDeeConfig(
        follow_tf="world", fixed_frame="world", topics=topics))

    def camera(i: int) -> fl.ImagePanel:
        return fl.ImagePanel(title=f"uav{i} camera", config=fl.ImageConfig(
            image_mode=fl.ImageModeConfig(
                image_topic=f"/uav{i}/camera/image",
                annotations={f"/uav{i}/camera/features": fl.ImageAnnotationSettings(
                    visible=False)})))  # drawn on demand: toggle in the panel

    plots = fl.PlotPanel(title="team formation error", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value="/ground/team_error.err", label="ground (estimates)")]))
    links = fl.PlotPanel(title="wire bytes/s per link (budget: budget_bytes_per_s)",
                         config=fl.PlotConfig(paths=[
                             fl.PlotSeries(value=f'/links/wire.links["uav{i}->uav{j}"]',
                                           label=f"uav{i}->uav{j}")
                             for i in range(n_vehicles) for j in range(n_vehicles) if i != j
                         ][:12] + [fl.PlotSeries(value="/links/wire.budget_bytes_per_s",
                                                 label="budget")]))
    phase = fl.StateTransitionsPanel(title="phases", config=fl.StateTransitionsConfig(paths=[
        fl.StateTransitionsSeries(value="/ground/phase.phase", label="mission")] + [
        fl.StateTransitionsSeries(value=f"/uav{i}/status.phase", label=f"uav{i}")
        for i in range(n_vehicles)]))
    log = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render="/log"))
    cams = [fl.SplitItem(content=camera(i)) for i in range(min(2, n_vehicles))]
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=3, content=three_d),
            fl.SplitItem(proportion=1, content=phase)])),
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(content=fl.SplitContainer(direction="row", items=cams)),
            fl.SplitItem(content=plots), fl.SplitItem(content=links),
            fl.SplitItem(content=log)]))]))
    return layout.to_json()


def main(argv: list[str] | None = None) -> int:
    """Write :data:`LAYOUT_FILE` (or the path given)."""
    args = sys.argv[1:] if argv is None else argv
    path = Path(args[0]) if args else LAYOUT_FILE
    path.write_text(build_layout() + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
