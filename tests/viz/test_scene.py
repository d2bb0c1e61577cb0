"""The scene pictures on a tiny world: the per-step events, the evidence, the bird's-eye
picture (its plans found by their colours, the off-road marker where a plan leaves the road)
and the inputs / internals page."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest
import torch
from matplotlib.colors import to_rgb
from matplotlib.image import imread

from idol_rl.data.keys import BEVClass
from idol_rl.viz import COLOURS, explain_scenes, inputs_panel, save_figure, scene_bev, step_events
from idol_rl.viz.common import BEV_CLASS_COLOURS
from tests.sensors.conftest import with_objects
from tests.viz.conftest import sideways


def pixels_of(png, colour: str, tol: float = 0.02, *, width: float = 1.0) -> int:
    """How many pixels of a PNG (of its left ``width`` share) have the colour (to within
    ``tol`` per channel)."""
    image = imread(png)[..., :3]
    image = image[:, : int(image.shape[1] * width)]
    return int((np.abs(image - np.array(to_rgb(colour))) <= tol).all(-1).sum())


#: the map's share of a scene picture's width (the sub-metrics panel is to its right)
MAP = 0.65


@pytest.fixture(scope="module")
def evidence(viz_world):
    w = viz_world
    return explain_scenes(w["batch"], w["scorer"], w["planner"], indices=[3, 7], extra_plans={"off road": sideways(w["batch"])})


def test_step_events_flag_leaving_the_road_and_a_contact(viz_world):
    scene = viz_world["batch"][0]
    car_ahead = with_objects(scene, [(12.0, 0.0, 0.0, 4.0, 2.0, 1.6, 0)])  # a car on the ego's lane, 12 m ahead
    batch = torch.stack([car_ahead])
    plans = torch.zeros(1, 2, 8, 3)
    plans[:, 0, :, 0] = torch.linspace(2.5, 20.0, 8)  # straight ahead at 5 m/s: into the car
    plans[:, 1] = sideways(batch)
    scored = viz_world["scorer"](batch, plans, return_states=True)
    events = step_events(batch, scored["states"])
    assert events["off_road"].shape == events["collision"].shape == (1, 2, 41)
    assert events["off_road_corners"].shape == (1, 2, 41, 4)
    assert bool(events["collision"][0, 0].any()) and not bool(events["collision"][0, 0, 0])  # the contact comes later
    assert float(scored["nc"][0, 0]) == 0.0  # the scorer counts it too
    # off-road steps are exactly where DAC looks: a plan with any has DAC 0, one without DAC 1
    for p in range(2):
        assert bool(events["off_road"][0, p].any()) == (float(scored["dac"][0, p]) == 0.0)
    assert bool(events["off_road"][0, 1].any()) and not bool(events["off_road"][0, 1, 0])
    assert torch.equal(events["off_road"], events["off_road_corners"].any(-1))


def test_explain_scenes_gathers_every_plan(evidence, viz_world):
    e = evidence[0]
    assert [x.index for x in evidence] == [3, 7]
    assert list(e.plans) == ["chosen", "oracle", "human", "pdm_closed", "off road"]
    k = viz_world["planner"].anchors.shape[0]
    assert e.candidates["pdms"].shape == (k,) and e.output["plan", "trajectory"].shape == (k, 8, 3)
    assert e.plans["oracle"].metrics["pdms"] == pytest.approx(float(e.candidates["pdms"].max()))
    assert e.plans["chosen"].metrics["pdms"] == pytest.approx(float(e.candidates["pdms"][e.chosen]))
    assert torch.equal(e.plans["chosen"].trajectory, e.output["plan", "trajectory"][e.chosen])
    assert e.plans["off road"].metrics["dac"] == 0.0 and bool(e.plans["off road"].off_road.any())
    assert e.output["plan", "idm_spatial_map_iterations"].shape[1] == viz_world["planner"].config.refinement.iterations
    assert not viz_world["planner"].recording_iterations  # switched off again
    assert ("plan", "idm_spatial_map_iterations") not in viz_world["planner"].out_keys
    with pytest.raises(ValueError, match="clashes"):
        explain_scenes(viz_world["batch"], viz_world["scorer"], extra_plans={"human": sideways(viz_world["batch"])})


def test_scene_bev_shows_the_plans_and_the_off_road_marker(evidence, viz_world, tmp_path):
    path = scene_bev(evidence[1], tmp_path / "scene_7_bev.png", dpi=80)
    assert path == tmp_path / "scene_7_bev.png" and path.stat().st_size > 20_000
    assert imread(path).shape[:2] == (round(8.5 * 80), 12 * 80)
    for name in ("chosen", "oracle", "human", "off_road"):
        assert pixels_of(path, COLOURS[name], width=MAP) > 30, name
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask  # as open() would make it, not the temporary file's 0600
    # the human plan alone stays on the road: no off-road marker
    on_road = explain_scenes(viz_world["batch"][1:], viz_world["scorer"])[0]
    assert not bool(on_road.plans["human"].off_road.any())
    plain = scene_bev(on_road, tmp_path / "human.png", dpi=80)
    assert pixels_of(plain, COLOURS["off_road"]) == 0 and pixels_of(plain, COLOURS["chosen"]) == 0
    assert pixels_of(plain, COLOURS["human"], width=MAP) > 30


def test_inputs_panel_shows_sensors_bev_and_internals(evidence, viz_world, tmp_path):
    path = inputs_panel(evidence[0], tmp_path / "scene_3_inputs.png", dpi=60)
    assert path.stat().st_size > 20_000
    assert pixels_of(path, BEV_CLASS_COLOURS[BEVClass.ROAD]) > 100  # the BEV maps' road
    assert pixels_of(path, BEV_CLASS_COLOURS[BEVClass.EGO]) > 10  # the expert's ego box in the targets
    full = imread(path).shape[0]
    sensors_only = explain_scenes(viz_world["batch"][:1], viz_world["scorer"])[0]
    fig = inputs_panel(sensors_only)  # no planner: the sensor and target rows only
    assert len(fig.axes) == 2 + 1 + 4  # camera, LiDAR, BEV target now and at 4 future times
    small = imread(save_figure(fig, tmp_path / "sensors.png", dpi=60)).shape[0]
    assert small < full


def test_save_figure_leaves_nothing_half_written(tmp_path, evidence, monkeypatch):
    fig = scene_bev(evidence[0])

    def broken(f, **kw):
        f.write(b"\x89PNG half")
        raise OSError("disk full")

    monkeypatch.setattr(fig, "savefig", broken)
    with pytest.raises(OSError, match="disk full"):
        save_figure(fig, tmp_path / "scene.png")
    assert list(tmp_path.iterdir()) == []
