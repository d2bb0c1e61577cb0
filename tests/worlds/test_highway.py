"""The embedded highway world: families, determinism, expert quality, map export, splits."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from idol_rl.data import keys as K
from idol_rl.data import load_scenes, validate
from idol_rl.data.keys import AreaKind, Family, LaneKind, ObjectClass, Split
from idol_rl.worlds.highway import expert_quality, generate_dataset, generate_scene, scene_family, scene_seed
from idol_rl.worlds.highway.roads import lane_indices
from idol_rl.worlds.highway.scene import simulate_scene_with_context


@pytest.fixture(scope="session")
def quality_dataset(tmp_path_factory, small_dataset):
    """96 train scenes with the same seed as small_dataset, by 2 worker processes."""
    out = tmp_path_factory.mktemp("datasets") / "quality"
    path, manifest = generate_dataset(out, 96, seed=3, workers=2, progress=False)
    return path, manifest


def points_in_corridors(points: np.ndarray, centerline: np.ndarray, point_valid: np.ndarray,
                        width: np.ndarray, seg_mask: np.ndarray) -> np.ndarray:
    """[Q] points inside any masked segment corridor (flat ends, round interior joins): an
    independent numpy check of the export against highway-env's own lanes."""
    q = points[:, None, None, :]  # [Q, 1, 1, 2]
    a, b = centerline[None, :, :-1], centerline[None, :, 1:]  # [1, S, P-1, 2]
    piece_valid = point_valid[:, :-1] & point_valid[:, 1:]
    ab = b - a
    t = np.sum((q - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-9)
    foot = a + np.clip(t, 0, 1)[..., None] * ab
    dist = np.linalg.norm(q - foot, axis=-1)  # [Q, S, P-1]
    half = (width / 2)[None, :, None]
    inside = (dist <= half) & (t >= 0) & (t <= 1) & piece_valid[None]
    # round joins at interior vertices
    interior = point_valid.copy()
    first = np.argmax(point_valid, axis=1)
    last = point_valid.shape[1] - 1 - np.argmax(point_valid[:, ::-1], axis=1)
    interior[np.arange(len(interior)), first] = False
    interior[np.arange(len(interior)), last] = False
    dv = np.linalg.norm(points[:, None, None, :] - centerline[None], axis=-1)  # [Q, S, P]
    inside_v = (dv <= (width / 2)[None, :, None]) & interior[None]
    hit = inside.any(-1) | inside_v.any(-1)  # [Q, S]
    return (hit & seg_mask[None]).any(-1)


def _numpy(scene) -> dict[str, np.ndarray]:
    return {".".join(k): v.numpy() for k, v in scene.items(include_nested=True, leaves_only=True)}


def test_same_seed_gives_bit_identical_scenes():
    a, b = generate_scene(5, Split.TRAIN, seed=1), generate_scene(5, Split.TRAIN, seed=1)
    assert (a == b).all()
    c = generate_scene(6, Split.TRAIN, seed=1)
    assert not torch.equal(a["world", "objects", "pose"], c["world", "objects", "pose"])


def test_scenes_do_not_depend_on_workers_or_dataset_size(small_dataset, quality_dataset):
    one = load_scenes(small_dataset[0])  # 24 scenes, 1 worker
    two = load_scenes(quality_dataset[0])[:24]  # 96 scenes, 2 workers, same seed
    assert (one.to_tensordict() == two.to_tensordict()).all()


@pytest.mark.parametrize("family", list(Family), ids=lambda f: f.name.lower())
def test_every_family_yields_valid_scenes(family_scenes, family):
    sel = family_scenes[family_scenes["meta", "family"] == int(family)]
    assert sel.shape[0] == 2
    validate(sel)
    for scene in sel:
        pose = scene["world", "ego", "pose"]
        assert torch.allclose(pose[K.CURRENT_INDEX], torch.zeros(3), atol=1e-5), "the log is not in the t = 0 rear-axle frame"
        idx = K.CURRENT_INDEX + K.PLAN_STRIDE * torch.arange(1, 9)
        assert torch.equal(scene["expert", "trajectory"], pose[idx])
        assert scene["world", "route", "valid"].sum() > 200, "route shorter than 100 m"
        assert scene["world", "map", "lane_on_route"].any()
        assert scene["world", "objects", "valid"].any()
        status = scene["obs", "ego_status"]
        assert status[:4].sum() == 1 and int(status[:4].argmax()) == int(scene["world", "route", "command"])
        assert torch.allclose(status[4:6], scene["world", "ego", "velocity"][K.CURRENT_INDEX])
        if family == Family.INTERSECTION:
            assert scene["world", "lights", "valid"].sum() == 12
            assert scene["world", "lights", "on_route"].sum() == 1
            assert (scene["world", "map", "lane_kind"] == int(LaneKind.CONNECTOR)).any()
            assert (scene["world", "map", "area_kind"][scene["world", "map", "area_valid"]] == int(AreaKind.INTERSECTION)).any()
        if family == Family.ROUNDABOUT:
            assert (scene["world", "map", "area_kind"][scene["world", "map", "area_valid"]] == int(AreaKind.ROUNDABOUT)).sum() == 16
        if family in (Family.HIGHWAY_DENSE, Family.HIGHWAY_SPARSE):
            assert (scene["world", "map", "area_kind"][scene["world", "map", "area_valid"]] == int(AreaKind.CARPARK)).any()


def test_expert_stays_on_road_and_touches_nothing(quality_dataset):
    """The issue's bar: off-road and contact each in at most 1% of scenes (measured: see manifest)."""
    path, manifest = quality_dataset
    scenes = load_scenes(path)
    flags = [expert_quality(_numpy(scenes[i])) for i in range(scenes.shape[0])]
    offroad = np.mean([f["offroad"] for f in flags])
    contact = np.mean([f["collision"] for f in flags])
    print(f"\nexpert off-road rate {offroad:.2%}, contact rate {contact:.2%} over {len(flags)} scenes")
    assert offroad <= 0.01 and contact <= 0.01
    assert manifest["quality"]["all"]["offroad_rate"] == pytest.approx(offroad)


def test_every_navsim_object_class_occurs(quality_dataset, family_scenes):
    scenes = load_scenes(quality_dataset[0])
    cls = torch.cat([scenes["world", "objects", "class"][scenes["world", "objects", "valid"][:, :, K.CURRENT_INDEX]],
                     family_scenes["world", "objects", "class"][family_scenes["world", "objects", "valid"][:, :, K.CURRENT_INDEX]]])
    seen = {ObjectClass(int(c)) for c in cls.unique()}
    assert seen == set(ObjectClass), f"missing classes: {set(ObjectClass) - seen}"
    agents = scenes["world", "objects", "is_agent"][scenes["world", "objects", "valid"][:, :, 0]]
    assert agents.any() and (~agents).any()


def test_quality_check_detects_offroad_and_contact(family_scenes):
    """The checks can fail: push the ego 30 m sideways, or put a car on top of it."""
    scene = _numpy(family_scenes[0])
    assert expert_quality(scene) == {"offroad": False, "collision": False}
    moved = dict(scene)
    moved["world.ego.pose"] = scene["world.ego.pose"].copy()
    moved["world.ego.pose"][:, 1] += 30.0
    assert expert_quality(moved)["offroad"]
    hit = dict(scene)
    hit["world.objects.pose"] = scene["world.objects.pose"].copy()
    hit["world.objects.pose"][0, :, :] = scene["world.ego.pose"][None, :, :] + np.array([1.4, 0.0, 0.0])
    hit["world.objects.valid"] = np.ones_like(scene["world.objects.valid"])
    assert expert_quality(hit)["collision"]


@pytest.mark.parametrize("family", [Family.HIGHWAY_DENSE, Family.MERGE, Family.INTERSECTION, Family.ROUNDABOUT, Family.CURVED],
                         ids=lambda f: f.name.lower())
def test_map_export_agrees_with_highway_env_lanes(family):
    """Corridors of the exported segments hold the same points as highway-env's on_lane."""
    arrays, ctx = simulate_scene_with_context(scene_seed(0, Split.TRAIN, 3), family, Split.TRAIN)
    net = ctx.road.network
    rng = np.random.default_rng(0)
    centre = arrays["world.map.lane_centerline"].astype(np.float64)
    pv, width = arrays["world.map.lane_point_valid"], arrays["world.map.lane_width"].astype(np.float64)
    lane_id = arrays["world.map.lane_id"]
    checked = 0
    for lid, index in enumerate(lane_indices(net)):
        if not (lane_id == lid).any():
            continue
        lane = net.get_lane(index)
        seg = lane_id == lid
        # the stretch of this lane inside the map crop, in highway-env's lane coordinate
        inv = ctx.frame.rot.T
        world_pts = centre[seg][pv[seg]] @ inv.T + ctx.frame.origin
        s_in = [lane.local_coordinates(q)[0] for q in world_pts]
        lo, hi = max(min(s_in), 1.0), min(max(s_in), lane.length - 1.0)
        if hi <= lo:
            continue
        # highway-env's SineLane measures its lateral coordinate across the straight base
        # line, not across the curve; away from the border both agree
        margin = 0.35 if type(lane).__name__ == "SineLane" else 0.02
        for _ in range(25):
            s = rng.uniform(lo, hi)
            r = rng.uniform(-1.2, 1.2) * lane.width_at(s) / 2
            if abs(abs(r) - lane.width_at(s) / 2) < margin:
                continue
            world_p = lane.position(s, r)
            p = ctx.frame.points(world_p[None])
            if not (-55 < p[0, 0] < 195 and abs(p[0, 1]) < 95):
                continue  # near the map crop
            mine = bool(points_in_corridors(p, centre, pv, width, seg)[0])
            theirs = bool(lane.on_lane(world_p))
            assert mine == theirs, f"lane {index} at s={s:.1f} r={r:.2f}: export {mine}, highway-env {theirs}"
            # distance to the exported centreline equals highway-env's lateral distance
            pts = centre[seg][pv[seg]]
            d = np.min(np.linalg.norm(pts - p, axis=-1))
            if margin < 0.1:
                assert d == pytest.approx(lane.distance(world_p), abs=0.26)  # points are <= 0.5 m apart
            checked += 1
    assert checked > 50


def test_splits_are_disjoint():
    seeds = {s: {scene_seed(0, s, i) for i in range(500)} for s in Split}
    for a in Split:
        for b in Split:
            if a < b:
                assert not seeds[a] & seeds[b], f"splits {a.name} and {b.name} share seeds"
    firsts = [generate_scene(0, s) for s in Split]
    for i in range(len(firsts)):
        for j in range(i + 1, len(firsts)):
            assert not torch.equal(firsts[i]["world", "objects", "pose"], firsts[j]["world", "objects", "pose"])
    hard = [scene_family(0, Split.HARD, i) for i in range(400)]
    assert Family.HIGHWAY_SPARSE not in hard and hard.count(Family.INTERSECTION) > hard.count(Family.CURVED)


def test_manifest_describes_the_dataset(small_dataset):
    path, manifest = small_dataset
    assert manifest["world"] == "highway" and manifest["world_version"]
    assert manifest["split"] == "train" and manifest["seed"] == 3
    assert sum(manifest["families"].values()) == 24
    scenes = load_scenes(path)
    assert manifest["scene_seeds"] == scenes["meta", "seed"].tolist()
    assert scenes["meta", "scene_id"].tolist() == list(range(24))


def test_failed_generation_leaves_nothing_behind(tmp_path, monkeypatch):
    import idol_rl.worlds.highway.generate as G

    calls = {"n": 0}
    real = G.simulate_scene

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("simulated crash")
        return real(*args, **kwargs)

    monkeypatch.setattr(G, "simulate_scene", flaky)
    with pytest.raises(RuntimeError, match="simulated crash"):
        generate_dataset(tmp_path / "ds", 5, workers=1, progress=False)
    assert [p.name for p in tmp_path.iterdir()] == [".ds.lock"]  # only the writers' lock file
    with pytest.raises(ValueError, match="num_scenes must be positive"):
        generate_dataset(tmp_path / "ds", 0, progress=False)
