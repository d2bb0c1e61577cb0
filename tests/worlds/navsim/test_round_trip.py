"""Round trip of the embedded world through NAVSIM's layout: highway scenes -> idol-rl export
(2 Hz log pickles, a nuPlan GeoPackage) -> the NAVSIM world's reader -> the same scene
contract. Which entries come back exactly, which are lossy and by how much (and why): the
tolerances below, measured on these scenes, are the README's table."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from idol_rl.data import validate
from idol_rl.data.keys import CURRENT_INDEX, PLAN_STRIDE
from tests.worlds.navsim.plans import round_trip_plans

FRAME_STEPS = torch.arange(14) * PLAN_STRIDE  # log steps of the 2 Hz frames (t = -1.5 .. 5.0 s)
EXACT = 1e-4  # m, rad, m/s: float32 values through float64 global UTM coordinates and back


def wrapped(a):
    return torch.atan2(torch.sin(a), torch.cos(a))


def test_read_back_scenes_follow_the_contract(highway_scenes, read_back):
    validate(read_back)
    assert read_back.shape == highway_scenes.shape
    assert torch.equal(read_back["meta", "scene_id"], highway_scenes["meta", "scene_id"])
    assert torch.equal(read_back["meta", "split"], highway_scenes["meta", "split"])
    assert (read_back["meta", "family"] == -1).all()  # NAVSIM scenes have no highway family


@pytest.mark.parametrize("key", [("expert", "trajectory"), ("obs", "history"), ("obs", "ego_status")])
def test_what_the_frames_hold_comes_back_exactly(highway_scenes, read_back, key):
    """The 2 Hz frames carry the expert poses, the history and the ego status at t = 0."""
    a, b = highway_scenes[key], read_back[key]
    if a.shape[-1] == 3:
        assert (a[..., :2] - b[..., :2]).abs().max() < EXACT and wrapped(a[..., 2] - b[..., 2]).abs().max() < EXACT
    else:
        assert (a - b).abs().max() < EXACT


def test_ego_log_exact_at_the_frames_and_interpolated_between(highway_scenes, read_back):
    a, b = highway_scenes["world", "ego"], read_back["world", "ego"]
    for k in ("pose", "velocity", "acceleration"):
        d = (a[k] - b[k])[:, FRAME_STEPS]
        if k == "pose":
            d[..., 2] = wrapped(d[..., 2])
        assert d.abs().max() < EXACT, k
    # between the frames: linear interpolation of a 10 Hz log sampled at 2 Hz (NAVSIM's logs
    # have nothing between their frames); the pose is off by at most a 0.5 s chord's sagitta
    between = (a["pose"] - b["pose"])[:, CURRENT_INDEX - 15: CURRENT_INDEX + 41, :2].norm(dim=-1)
    assert between.max() < 0.5, float(between.max())  # measured 0.29 m (roundabout scene)
    # the scorer's start state reads pose, velocity and acceleration at t = 0 only: exact
    for k in ("pose", "velocity", "acceleration"):
        assert (a[k][:, CURRENT_INDEX] - b[k][:, CURRENT_INDEX]).abs().max() < EXACT


def _match_objects(a, b):
    """Index of each valid original object among the read-back ones (by the box at t = 0)."""
    pa, pb = a["pose"][:, CURRENT_INDEX, :2], b["pose"][:, CURRENT_INDEX, :2]
    d = (pa[:, None] - pb[None]).norm(dim=-1)
    d[:, ~b["valid"][:, CURRENT_INDEX]] = float("inf")
    return d.argmin(1), d.min(1).values


def test_objects_exact_at_the_frames_and_interpolated_between(highway_scenes, read_back):
    for i in range(highway_scenes.shape[0]):
        a, b = highway_scenes[i]["world", "objects"], read_back[i]["world", "objects"]
        assert int(a["valid"][:, CURRENT_INDEX].sum()) == int(b["valid"][:, CURRENT_INDEX].sum())
        idx, gap = _match_objects(a, b)
        on = a["valid"][:, CURRENT_INDEX]
        idx, gap = idx[on], gap[on]
        assert gap.max() < EXACT
        assert len(set(idx.tolist())) == len(idx)  # one to one
        for k in ("size", "class", "is_agent"):
            assert torch.equal(a[k][on], b[k][idx]) if k != "size" else (a[k][on] - b[k][idx]).abs().max() < EXACT
        assert torch.equal(a["valid"][on], b["valid"][idx])
        pa, pb = a["pose"][on], b["pose"][idx]
        d = (pa[..., :2] - pb[..., :2]).norm(dim=-1)  # [M, T]
        h = wrapped(pa[..., 2] - pb[..., 2]).abs()
        assert d[:, FRAME_STEPS].max() < EXACT and h[:, FRAME_STEPS].max() < EXACT
        # between frames: NAVSIM's linear 2 Hz -> 10 Hz interpolation (MetricCacheProcessor)
        assert d.max() < 1.0 and h.max() < 0.35, (i, float(d.max()), float(h.max()))
        v = (a["velocity"][on] - b["velocity"][idx]).norm(dim=-1)
        assert v[:, FRAME_STEPS].max() < EXACT and v.max() < 4.0, (i, float(v.max()))


def _lines(scene):
    mp = scene["world", "map"]
    return [mp["lane_centerline"][k][mp["lane_point_valid"][k]].double().numpy() for k in torch.nonzero(mp["lane_valid"]).flatten()]


def test_lanes_have_the_same_geometry_and_attributes(highway_scenes, read_back):
    """The lane pieces come back on the same polylines with the same kind, width, speed
    limit and route flag. The pieces themselves may be cut differently where the highway
    world's centreline points lie more than 0.5 m apart (its roundabout and curved lanes; the
    contract asks for <= 0.5 m): the reader densifies those (the corridor is the same)."""
    shapely = pytest.importorskip("shapely")
    for i in range(highway_scenes.shape[0]):
        a, b = highway_scenes[i], read_back[i]
        la, lb = _lines(a), _lines(b)
        ga = shapely.MultiLineString(la)
        # every read-back point lies on an original centreline
        for pts in lb:
            assert max(ga.distance(shapely.Point(p)) for p in pts) < EXACT
        # every original point inside the crop is a read-back point
        gb = shapely.MultiLineString(lb)
        for pts in la:
            inside = pts[(pts[:, 0] > -60) & (pts[:, 0] < 200) & (np.abs(pts[:, 1]) < 100)]
            assert all(gb.distance(shapely.Point(p)) < EXACT for p in inside)
        ma, mb = a["world", "map"], b["world", "map"]
        for attr in ("lane_kind", "lane_on_route", "lane_width", "lane_speed_limit"):
            def per_point(mp, lines, attr=attr):
                valid = torch.nonzero(mp["lane_valid"]).flatten()
                return {tuple(np.round(p, 3)): float(mp[attr][k]) for k, pts in zip(valid, lines, strict=True) for p in pts[1:-1]}
            pa, pb = per_point(ma, la), per_point(mb, lb)
            shared = set(pa) & set(pb)
            assert len(shared) > 0.8 * len(pa)
            assert all(abs(pa[p] - pb[p]) < 1e-5 for p in shared), attr
        # lane identity: pieces of one read-back lane are pieces of one original lane
        assert int(mb["lane_valid"].sum()) >= int(ma["lane_valid"].sum())


@pytest.mark.parametrize("group", ["map_area", "lights"])
def test_areas_and_lights_come_back_exactly(highway_scenes, read_back, group):
    if group == "lights":
        keys = [("world", "lights", k) for k in ("polygon", "vertex_valid", "red", "on_route", "valid")]
        assert highway_scenes["world", "lights", "red"].any() and highway_scenes["world", "lights", "on_route"].any()
    else:
        keys = [("world", "map", k) for k in ("area_polygon", "area_vertex_valid", "area_kind", "area_valid")]
    for key in keys:
        a, b = highway_scenes[key], read_back[key]
        assert (a.double() - b.double()).abs().max() < EXACT, key


def test_route_is_derived_as_pdm_closed_derives_it(highway_scenes, read_back):
    """The route centreline is derived from the roadblocks, starting on the route lane that
    holds the ego's rear axle (PDM-Closed's starting lane). The highway world's route starts on
    the lane the ego is changing *to*: in scene 2 (dense highway) the ego is mid lane change
    and its rear axle is still in the lane it leaves, so the derived route is one lane (4 m) over.
    In the other scenes it is the highway route over the expert's 4 s. Beyond the exported
    map crop (200 m; the highway route runs 290 m) export writes the route as one more lane,
    unless the route comes back into the crop (the roundabout: the route ends there)."""
    shapely = pytest.importorskip("shapely")
    for i in range(highway_scenes.shape[0]):
        ra, rb = highway_scenes[i]["world", "route"], read_back[i]["world", "route"]
        la = shapely.LineString(ra["centerline"][ra["valid"]].double().numpy())
        lb = shapely.LineString(rb["centerline"][rb["valid"]].double().numpy())
        gaps = [abs(la.distance(shapely.Point(p)) - lb.distance(shapely.Point(p)))
                for p in highway_scenes[i]["expert", "trajectory"][:, :2].double().numpy()]
        if i == 2:
            assert abs(gaps[-1] - 4.0) < 0.05  # one lane over
            rear_axle = shapely.Point(0.0, 0.0)
            assert lb.distance(rear_axle) < la.distance(rear_axle)  # the lane the ego's rear axle is in
        else:
            assert max(gaps) < 1e-3, (i, gaps)
        assert int(rb["valid"].sum()) <= int(ra["valid"].sum())
        assert int(ra["command"]) == int(rb["command"])
        if i == 0:  # as long as the highway route (scene 2's runs one lane over, the roundabout's comes back into the crop)
            assert abs(lb.length - la.length) < 1.0, (lb.length, la.length)


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_pdms_of_plans_on_read_back_scenes(highway_scenes, read_back, version):
    """Scores of five plans per scene on the read-back scenes. Every difference comes from the
    derived route centreline: with the read-back route put into the original scenes the
    scores are identical (the 2 Hz -> 10 Hz objects change nothing here). Measured against
    the originals: scene 0 identical; scene 1 (roundabout, whose highway lanes have points up
    to 8 m apart, densified on read) EP 0.014; scene 2 (the lane change above) EP 0.049 (v1)
    / 0.103 (v2) and LK 1 -> 0 for one plan: PDMS <= 0.021, EPDMS <= 0.18."""
    from idol_rl.sim import PDMScorer

    scorer = PDMScorer(version)
    plans = round_trip_plans(highway_scenes)
    a, b = scorer(highway_scenes, plans), scorer(read_back, plans)
    swapped = highway_scenes.clone()
    swapped["world", "route"] = read_back["world", "route"].clone()
    s = scorer(swapped, plans)
    key = scorer.aggregate_key
    for m in (*scorer.metric_keys, key):
        assert (s[m] - b[m]).abs().max() <= 1e-6, m
        if m not in ("ep", "lk", key):
            assert (a[m] - b[m]).abs().max() <= 1e-6, m
    assert (a[key][0] - b[key][0]).abs().max() <= 1e-6  # the intersection scene: identical
    assert (a["ep"] - b["ep"]).abs().max() < (0.06 if version == "v1" else 0.11)
    assert (a[key] - b[key]).abs().max() < (0.025 if version == "v1" else 0.2)


def test_logs_have_the_fields_navsim_reads(exported, highway_scenes):
    root, manifest = exported
    assert manifest["logs"] == [f"idol-test-{i:06d}" for i in range(3)] and manifest["sensor_blobs"] is False
    tokens = set()
    for name in manifest["logs"]:
        frames = pickle.loads((root / "navsim_logs" / "test" / f"{name}.pkl").read_bytes())
        assert isinstance(frames, list) and len(frames) == 14
        for k, f in enumerate(frames):
            assert f["log_name"] == name and f["map_location"] == "us-nv-las-vegas-strip"
            assert f["timestamp"] - frames[0]["timestamp"] == k * 500_000  # 2 Hz, microseconds
            assert np.asarray(f["ego2global_translation"]).shape == (3,) and np.asarray(f["ego2global_rotation"]).shape == (4,)
            assert abs(np.linalg.norm(f["ego2global_rotation"]) - 1) < 1e-12
            assert np.asarray(f["ego_dynamic_state"]).shape == (4,) and np.asarray(f["driving_command"]).sum() == 1
            n = len(f["anns"]["gt_names"])
            assert np.asarray(f["anns"]["gt_boxes"]).shape == (n, 7) and np.asarray(f["anns"]["gt_velocity_3d"]).shape == (n, 3)
            assert len(f["anns"]["track_tokens"]) == len(f["anns"]["instance_tokens"]) == n
            # all eight (NAVSIM's Cameras.from_camera_dict reads every key); idol-rl renders the front three
            assert set(f["cams"]) == {"CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0"}
            assert all(set(c) == {"data_path", "sensor2lidar_rotation", "sensor2lidar_translation", "cam_intrinsic", "distortion"}
                       for c in f["cams"].values())
            assert len(f["roadblock_ids"]) > 0 and (f["traffic_lights"] == []) == (k < 3 or name != "idol-test-000000")
            tokens.add(f["token"])
    assert len(tokens) == 3 * 14  # tokens are unique


def test_map_has_the_nuplan_layers(exported):
    from idol_rl.worlds.navsim.map_file import SCHEMA, layer_names, read_layer

    root, manifest = exported
    path = root / "maps" / manifest["location"] / manifest["map_version"] / "map.gpkg"
    assert set(layer_names(path)) == set(SCHEMA) | {"meta"}
    meta = read_layer(path, "meta", ("key", "value"))
    assert dict(zip(meta.columns["key"], meta.columns["value"], strict=True))["projectedCoordSystem"] == "EPSG:32611"
    lanes = read_layer(path, "lanes_polygons", ("lane_fid", "lane_group_fid", "speed_limit_mps"))
    assert np.array_equal(lanes.columns["lane_fid"], lanes.fids)  # nuPlan looks lanes up by lane_fid
    connectors = read_layer(path, "lane_connectors", ("entry_lane_fid", "exit_lane_fid", "lane_group_connector_fid"))
    assert len(connectors) > 0 and np.isfinite(connectors.columns["entry_lane_fid"]).any()
    assert len(read_layer(path, "intersections", ("intersection_type_fid",))) > 0
    # coordinates are global (UTM-size) metres, far from the scenes' own frames
    assert lanes.geometry[0].centroid.x > 6e5


def test_import_streams_in_chunks_to_the_same_dataset(exported, read_back, tmp_path, monkeypatch):
    """import_dataset spills every CHUNK_SCENES scenes to disk: with chunks of 2 the three
    scenes land in the dataset as read (with the sidecar naming their sensor files), and no
    chunk folder is left behind."""
    from idol_rl.data import load_scenes
    from idol_rl.data.keys import Split
    from idol_rl.worlds.navsim import SceneFilter, import_dataset, reader

    monkeypatch.setattr(reader, "CHUNK_SCENES", 2)
    root, _ = exported
    out, manifest = import_dataset(tmp_path / "ds", root, root / "maps", split=Split.TEST, log_folder="test",
                                   scene_filter=SceneFilter())
    scenes = load_scenes(out, verify=True)
    assert manifest["num_scenes"] == 3 and sorted(p.name for p in out.iterdir()) == ["manifest.json", "scenes", "sensor_files.json"]
    for key in read_back.keys(include_nested=True, leaves_only=True):
        assert torch.equal(scenes[key], read_back[key]), key


def test_tracks_follow_navsims_interpolation_rules(exported, tmp_path):
    """A track first seen at t = 0 is absent before; a track seen in one frame only is held at
    that state at every step (NAVSIM's StateInterpolator with start == end); a static object
    has velocity 0 whatever its log says."""
    import shutil

    from idol_rl.worlds.navsim import SceneFilter, Sizes, iter_scenes

    src, manifest = exported
    root = tmp_path / "export"
    shutil.copytree(src, root)
    path = root / "navsim_logs" / "test" / f"{manifest['logs'][2]}.pkl"
    frames = pickle.loads(path.read_bytes())
    late, once = frames[3]["anns"]["track_tokens"][0], frames[3]["anns"]["track_tokens"][1]

    def drop(frame, token):
        anns = frame["anns"]
        keep = [i for i, t in enumerate(anns["track_tokens"]) if t != token]
        for k in ("gt_names", "instance_tokens", "track_tokens"):
            anns[k] = [anns[k][i] for i in keep]
        for k in ("gt_boxes", "gt_velocity_3d"):
            anns[k] = np.asarray(anns[k])[keep]

    for k, frame in enumerate(frames):
        if k < 3:
            drop(frame, late)
        if k != 3:
            drop(frame, once)
    i = frames[3]["anns"]["track_tokens"].index(once)
    frames[3]["anns"]["gt_names"][i] = "traffic_cone"
    frames[3]["anns"]["gt_velocity_3d"][i] = [2.0, 1.0, 0.0]
    box_once = np.asarray(frames[3]["anns"]["gt_boxes"][i])
    path.write_bytes(pickle.dumps(frames))
    scene = [td for _, td in iter_scenes(root, root / "maps", "test", SceneFilter(), Sizes())][2]
    obj = scene["world", "objects"]
    at0 = obj["pose"][:, CURRENT_INDEX, :2]
    j_once = int((at0 - torch.tensor(box_once[:2], dtype=torch.float32)).norm(dim=-1).argmin())
    assert obj["valid"][j_once].all() and int(obj["class"][j_once]) == 3  # held everywhere, a cone
    assert (obj["pose"][j_once] - obj["pose"][j_once, CURRENT_INDEX]).abs().max() < 1e-6
    assert obj["velocity"][j_once].abs().max() == 0 and not bool(obj["is_agent"][j_once])
    starts = obj["valid"].float().argmax(1)
    assert (starts[obj["valid"].any(1)] == CURRENT_INDEX).sum() == 1  # the late track starts at t = 0


def test_export_continues_the_route_beyond_the_map_crop(highway_scenes):
    """route_extension: the dense-highway scene's route runs 290 m along the road, its map 200 m; the part
    beyond the last on-route lane point becomes one lane, all of it outside the crop."""
    from idol_rl.worlds.navsim.crop import Box
    from idol_rl.worlds.navsim.export import route_extension

    scene = highway_scenes[2]
    mp = scene["world", "map"]
    runs = [{"points": mp["lane_centerline"][k][mp["lane_point_valid"][k]].double().numpy(), "route": bool(mp["lane_on_route"][k]),
             "width": float(mp["lane_width"][k])} for k in torch.nonzero(mp["lane_valid"]).flatten()]
    box = Box(60.0, 200.0, 100.0)
    tail, limit, width = route_extension(scene, runs, box)
    assert not box.inside(tail).any() and tail[:, 0].max() > 270 and width == pytest.approx(4.0) and limit > 0
    assert route_extension(scene, runs, Box(60.0, 400.0, 100.0)) is None  # the route never leaves a 400 m crop
