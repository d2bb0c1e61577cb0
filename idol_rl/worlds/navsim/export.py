"""Write scenes of any idol-rl dataset in NAVSIM's layout (``idol-rl export``).

Each scene becomes one log of 14 frames at 2 Hz (t = -1.5 .. 5.0 s: NAVSIM's 4 history and
10 future frames, so NAVSIM's SceneLoader cuts exactly that scene from it), named
``idol-<split>-<scene_id>``. All scenes share one map, ``<location>/<version>/map.gpkg``:
scene i's map crop is placed in the global frame at the pose :func:`scene_origin` (a UTM-size
offset, 2 km apart, each turned by its own angle), so that a reader has to crop the map
around the ego and to handle large coordinates in float64, as on nuPlan's maps.

What each scene array becomes (see :mod:`idol_rl.worlds.navsim.layout` for the fields):

* ego log (10 Hz) -> ``ego2global_*`` and ``ego_dynamic_state`` of every 5th sample; the
  samples between frames are not written (NAVSIM's logs have none);
* objects -> ``anns`` of the frames where they are valid, boxes and velocities in that
  frame's ego frame; ``track_tokens`` one per object;
* lane segments -> one nuPlan lane (``LaneKind.LANE``) or lane connector
  (``LaneKind.CONNECTOR``) per run of consecutive pieces of a ``lane_id`` (pieces that share
  their two end points), its baseline path the run's points, its polygon the corridor
  (baseline buffered by half the width), its width in ``width_m``; every lane and connector
  is its own roadblock (lane group) or roadblock connector: the scene contract knows no
  grouping of parallel lanes, and one group per lane keeps ``lane_on_route`` exact;
* ``lane_on_route`` -> the frames' ``roadblock_ids`` (the groups of on-route lanes);
* the route beyond the map crop (the highway route runs 290 m ahead, its map 200 m) -> one
  more on-route lane outside the crop (:func:`route_extension`), so that a reader's route,
  derived from the roadblocks, does not end at the crop;
* area polygons -> ``intersections`` (``intersection_type_fid`` 0, roundabout sectors 1)
  and ``carpark_areas``;
* lights -> ``traffic_lights`` of the frames at t = 0 .. 5.0 s (the history frames get an
  empty list: the scene contract has no past light states); a light's polygon is written as
  its connector's polygon (``gen_lane_connectors_scaled_width_polygons``): the connector
  lane it covers when one overlaps it (IoU > 0.8), else a connector of its own without a
  baseline;
* ``route.centerline`` is not written: NAVSIM has none in its logs (readers derive it from
  the roadblocks, as PDM-Closed does).

Sensor blobs: ``lidar_path`` and ``cams`` (NAVSIM's eight cameras) name files under
``sensor_blobs/<split>/``; with a renderer (``idol-rl export sensor_blobs=true``: idol-rl's
synthetic sensors, the three front cameras CAM_L0 / CAM_F0 / CAM_R0 and the LiDAR) the
current frame's files are rendered and written (:mod:`blobs`; TransFuser reads only those,
and the renderer places the sensors at the current pose), else none are.
"""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path

import numpy as np
from tensordict import TensorDictBase

from idol_rl.data import keys as K
from idol_rl.data.dataset import atomic_write, atomic_write_text, staged_folder, write_manifest
from idol_rl.data.keys import AreaKind, LaneKind, Split
from idol_rl.worlds.navsim import layout as L
from idol_rl.worlds.navsim.blobs import CAMERAS, camera_entries, write_frame_blobs
from idol_rl.worlds.navsim.crop import Box
from idol_rl.worlds.navsim.map_file import INTERSECTION_TYPE, ROUNDABOUT_TYPE, Layer, write_map
from idol_rl.worlds.navsim.map_reader import Sizes
from idol_rl.worlds.navsim.optional import require

#: global position of scene 0's ego at t = 0 (m; UTM 11N magnitudes, as nuPlan's Las Vegas map)
ORIGIN = (664000.0, 3997000.0)
SPACING = 2000.0  # m between the scenes' origins (map crops reach at most ~300 m)
TIMESTAMP_US = 1_620_000_000_000_000  # first frame of scene 0
EXPORT_MANIFEST = "idol_rl_export.json"
EXPORT_VERSION = 1


def scene_origin(index: int) -> np.ndarray:
    """Global pose (x, y, heading; m, m, rad) of the current rear-axle frame of scene ``index``."""
    return np.array([ORIGIN[0] + SPACING * index, ORIGIN[1], float(L.wrap(0.3 + 0.9 * index))])


def token(*parts) -> str:
    """A 16-hex-digit token (NAVSIM's tokens are such strings), a pure function of ``parts``."""
    return hashlib.sha256("/".join(str(p) for p in parts).encode()).hexdigest()[:16]


def log_name(split: str, scene_id: int) -> str:
    return f"idol-{split}-{int(scene_id):06d}"


def _np(td: TensorDictBase, *key) -> np.ndarray:
    return td.get(key).detach().cpu().numpy()


# ----------------------------------------------------------------------------------------
# the log of one scene
# ----------------------------------------------------------------------------------------
def scene_frames(scene: TensorDictBase, name: str, origin: np.ndarray, location: str,
                 roadblock_ids: list[str], light_ids: list[str | None], start_us: int, blobs: Path | None = None,
                 renderer=None) -> list[dict]:
    """The 14 frame dicts (t = -1.5 .. 5.0 s, 2 Hz) of one scene (TensorDict []); with
    ``blobs`` (the split's sensor_blobs folder) and a ``renderer`` the current frame's LiDAR
    and cameras are rendered and written there (:mod:`blobs`)."""
    cameras = camera_entries(renderer)
    ego = _np(scene, "world", "ego", "pose").astype(np.float64)  # [T, 3]
    vel = _np(scene, "world", "ego", "velocity").astype(np.float64)
    acc = _np(scene, "world", "ego", "acceleration").astype(np.float64)
    o_pose = _np(scene, "world", "objects", "pose").astype(np.float64)  # [M, T, 3]
    o_vel = _np(scene, "world", "objects", "velocity").astype(np.float64)
    o_size = _np(scene, "world", "objects", "size").astype(np.float64)
    o_cls = _np(scene, "world", "objects", "class")
    o_valid = _np(scene, "world", "objects", "valid")
    red = _np(scene, "world", "lights", "red")
    command = np.zeros(4, np.int64)
    command[int(_np(scene, "world", "route", "command"))] = 1
    scene_token = token(name, "scene")
    if blobs is not None and renderer is not None:  # the current frame's: TransFuser reads no other
        tok = token(name, "frame", L.NUM_HISTORY_FRAMES - 1)
        write_frame_blobs(renderer, scene, blobs, f"{name}/MergedPointCloud/{tok}.pcd",
                          {cam: f"{name}/{cam}/{tok}.jpg" for cam in CAMERAS})
    track = [token(name, "track", m) for m in range(len(o_cls))]
    frames = []
    for k in range(L.NUM_HISTORY_FRAMES + L.NUM_FUTURE_FRAMES):
        j = k * K.PLAN_STRIDE  # log index of this frame
        here = ego[j]
        xy = L.from_frame(here[:2], origin)
        tok = token(name, "frame", k)
        on = np.flatnonzero(o_valid[:, j])
        boxes = np.zeros((len(on), 7))
        if len(on):
            boxes[:, :2] = L.to_frame(o_pose[on, j, :2], here)
            boxes[:, 2] = o_size[on, 2] / 2
            boxes[:, 3:6] = o_size[on]
            boxes[:, 6] = L.wrap(o_pose[on, j, 2] - here[2])
        velocity = np.zeros((len(on), 3))
        velocity[:, :2] = L.rotate(o_vel[on, j], -here[2]) if len(on) else np.zeros((0, 2))
        t_index = k - (L.NUM_HISTORY_FRAMES - 1)  # light state index (t = 0 .. 5.0 s)
        lights = [] if t_index < 0 else [(lid, bool(red[q, t_index])) for q, lid in enumerate(light_ids) if lid is not None]
        frames.append({
            "token": tok,
            "timestamp": int(start_us + round(j * K.DT * 1e6)),
            "log_name": name,
            "scene_token": scene_token,
            "map_location": location,
            "ego2global_translation": np.array([xy[0], xy[1], 0.0]),
            "ego2global_rotation": np.array(L.yaw_quaternion(float(origin[2] + here[2]))),
            "ego_dynamic_state": np.array([vel[j, 0], vel[j, 1], acc[j, 0], acc[j, 1]]),
            "driving_command": command.copy(),
            "roadblock_ids": list(roadblock_ids),
            "traffic_lights": lights,
            "lidar_path": f"{name}/MergedPointCloud/{tok}.pcd",
            "cams": {cam: {"data_path": f"{name}/{cam}/{tok}.jpg", **entry} for cam, entry in cameras.items()},
            "anns": {
                "gt_boxes": boxes,
                "gt_names": [L.NAME_OF_CLASS[int(c)] for c in o_cls[on]],
                "gt_velocity_3d": velocity,
                "instance_tokens": [token(name, "instance", int(m), k) for m in on],
                "track_tokens": [track[m] for m in on],
            },
        })
    return frames


# ----------------------------------------------------------------------------------------
# the map of one scene
# ----------------------------------------------------------------------------------------
def route_extension(scene: TensorDictBase, runs: list[dict], crop: Box) -> tuple[np.ndarray, float, float] | None:
    """The scene's route beyond its map crop: (points [N, 2] from the last route point an
    on-route lane covers, speed limit, width), or None when the route does not run on past
    the lanes or comes back into ``crop`` (then the extension would add lane pieces).

    The highway world's route runs 290 m ahead, its map crop 200 m; NAVSIM's route reaches
    as far as its roadblocks, and PDM-Closed treats the end of its centreline as a stopped
    lead. Without the extension a read-back route would end at the crop and PDM-Closed (EP's
    normaliser) would brake for it."""
    from scipy.spatial import cKDTree

    route = scene["world", "route"]
    pts = _np(route, "centerline").astype(np.float64)[_np(route, "valid")]
    limits = _np(route, "speed_limit")[_np(route, "valid")]
    on = [r for r in runs if r["route"] and len(r["points"]) >= 2]
    if len(pts) < 2 or not on:
        return None
    gap, _ = cKDTree(np.concatenate([r["points"] for r in on])).query(pts)
    covered = np.flatnonzero(gap < 1e-3)
    if len(covered) == 0 or covered[-1] >= len(pts) - 1:
        return None
    tail = pts[covered[-1]:]
    if crop.inside(tail).any():
        return None
    ends = [r for r in on if np.linalg.norm(r["points"][-1] - tail[0]) < 1e-3]
    width = ends[0]["width"] if ends else float(np.median([r["width"] for r in on]))
    return tail, float(limits[covered[-1]]), width


class MapBuilder:
    """Collects the map features of every exported scene (global frame), with one FID counter
    for all layers (nuPlan's ids are unique across lanes, connectors and their groups)."""

    def __init__(self, crop: Box | None = None):
        self.crop = crop or Box(Sizes.map_behind, Sizes.map_ahead, Sizes.map_side)
        self.next_fid = 1
        self.rows: dict[str, dict[str, list]] = {}

    def fid(self) -> int:
        self.next_fid += 1
        return self.next_fid - 1

    def add(self, layer: str, fid: int, geometry, **columns) -> None:
        rows = self.rows.setdefault(layer, {"fids": [], "geometry": [], "columns": {}})
        n = len(rows["fids"])
        rows["fids"].append(fid)
        rows["geometry"].append(geometry)
        for c, v in columns.items():
            rows["columns"].setdefault(c, [np.nan] * n).append(v)
        for vs in rows["columns"].values():
            if len(vs) < n + 1:
                vs.append(np.nan)

    def layers(self) -> dict[str, Layer]:
        out = {}
        for name, rows in self.rows.items():
            cols = {c: (np.array(v, object) if any(isinstance(x, str) for x in v) else np.array(v, np.float64))
                    for c, v in rows["columns"].items()}
            out[name] = Layer(np.array(rows["fids"], np.int64), np.array(rows["geometry"], object), cols)
        return out

    def add_scene(self, scene: TensorDictBase, origin: np.ndarray) -> tuple[list[str], list[str | None]]:
        """Add one scene's map; returns its route (roadblock ids) and the connector id of each
        light slot (None for padding)."""
        shapely = require("shapely")
        mp = scene["world", "map"]
        pts, pv = _np(mp, "lane_centerline").astype(np.float64), _np(mp, "lane_point_valid")
        width, lane_id, kind = _np(mp, "lane_width"), _np(mp, "lane_id"), _np(mp, "lane_kind")
        on_route, limit, valid = _np(mp, "lane_on_route"), _np(mp, "lane_speed_limit"), _np(mp, "lane_valid")
        # runs of consecutive pieces of one lane_id (pieces share their two end points)
        runs: list[dict] = []
        for s in np.flatnonzero(valid):
            p = pts[s][pv[s]]
            last = runs[-1] if runs else None
            if (last is not None and last["lane_id"] == lane_id[s] and len(last["points"]) >= 2 and len(p) >= 2
                    and np.allclose(last["points"][-2:], p[:2], atol=1e-6)):
                last["points"] = np.concatenate([last["points"], p[2:]])
                continue
            runs.append({"lane_id": lane_id[s], "points": p, "kind": int(kind[s]), "width": float(width[s]),
                         "route": bool(on_route[s]), "limit": float(limit[s])})
        route: list[str] = []
        connectors = []  # (fid, group fid, local corridor polygon, run)
        for run in runs:
            local = run["points"]
            if len(local) < 2:
                continue
            world = L.from_frame(local, origin)
            line = shapely.LineString(world)
            polygon = line.buffer(run["width"] / 2, cap_style="flat", join_style="round")
            fid, group = self.fid(), self.fid()
            run["fid"] = fid
            if run["kind"] == LaneKind.LANE:
                self.add("lanes_polygons", fid, polygon, lane_fid=fid, lane_group_fid=group, lane_index=0,
                         speed_limit_mps=run["limit"], width_m=run["width"])
                self.add("baseline_paths", self.fid(), line, lane_fid=fid)
                self.add("lane_groups_polygons", group, polygon)
            else:
                connectors.append((fid, group, shapely.LineString(local).buffer(run["width"] / 2, cap_style="flat",
                                                                               join_style="round"), run))
                self.add("baseline_paths", self.fid(), line, lane_connector_fid=fid)
            if run["route"]:
                route.append(str(group))
        extension = route_extension(scene, runs, self.crop)
        if extension is not None:  # the route beyond the map crop, as one more on-route lane
            local, limit, width = extension
            line = shapely.LineString(L.from_frame(local, origin))
            polygon = line.buffer(width / 2, cap_style="flat", join_style="round")
            fid, group = self.fid(), self.fid()
            self.add("lanes_polygons", fid, polygon, lane_fid=fid, lane_group_fid=group, lane_index=0, speed_limit_mps=limit,
                     width_m=width)
            self.add("baseline_paths", self.fid(), line, lane_fid=fid)
            self.add("lane_groups_polygons", group, polygon)
            route.append(str(group))
        lanes = [r for r in runs if r["kind"] == LaneKind.LANE and "fid" in r]

        def touching(point, end):  # the lane whose end (or start) lies within 1 m of point
            best = [r["fid"] for r in lanes if np.linalg.norm(r["points"][end] - point) < 1.0]
            return best[0] if best else np.nan

        # lights: each on the connector it covers, else on a connector of its own
        l_poly, l_vv = _np(scene, "world", "lights", "polygon").astype(np.float64), _np(scene, "world", "lights", "vertex_valid")
        l_route, l_valid = _np(scene, "world", "lights", "on_route"), _np(scene, "world", "lights", "valid")
        light_ids: list[str | None] = [None] * len(l_valid)
        polygon_of: dict[int, object] = {}
        for q in np.flatnonzero(l_valid):
            local = shapely.Polygon(l_poly[q][l_vv[q]])
            best, best_iou = None, 0.8
            for c in connectors:
                inter = c[2].intersection(local).area
                iou = inter / max(c[2].union(local).area, 1e-9)
                if iou > best_iou and c[0] not in polygon_of:
                    best, best_iou = c, iou
            world_poly = shapely.Polygon(L.from_frame(l_poly[q][l_vv[q]], origin))
            if best is None:
                fid, group = self.fid(), self.fid()
                self.add("lane_connectors", fid, None, lane_group_connector_fid=group, speed_limit_mps=np.nan)
                self.add("lane_group_connectors", group, world_poly)
                self.add("gen_lane_connectors_scaled_width_polygons", self.fid(), world_poly, lane_connector_fid=fid)
                if l_route[q]:
                    route.append(str(group))
            else:
                fid = best[0]
                polygon_of[fid] = world_poly
                if l_route[q] and str(best[1]) not in route:
                    route.append(str(best[1]))
            light_ids[q] = str(fid)
        for fid, group, _, run in connectors:
            world = L.from_frame(run["points"], origin)
            polygon = polygon_of.get(fid) or shapely.LineString(world).buffer(run["width"] / 2, cap_style="flat",
                                                                             join_style="round")
            self.add("lane_connectors", fid, shapely.LineString(world), entry_lane_fid=touching(run["points"][0], -1),
                     exit_lane_fid=touching(run["points"][-1], 0), lane_group_connector_fid=group,
                     speed_limit_mps=run["limit"], width_m=run["width"])
            self.add("lane_group_connectors", group, polygon)
            self.add("gen_lane_connectors_scaled_width_polygons", self.fid(), polygon, lane_connector_fid=fid)
        # areas
        a_poly, a_vv = _np(mp, "area_polygon").astype(np.float64), _np(mp, "area_vertex_valid")
        a_kind, a_valid = _np(mp, "area_kind"), _np(mp, "area_valid")
        for g in np.flatnonzero(a_valid):
            polygon = shapely.Polygon(L.from_frame(a_poly[g][a_vv[g]], origin))
            if a_kind[g] == AreaKind.CARPARK:
                self.add("carpark_areas", self.fid(), polygon)
            else:
                self.add("intersections", self.fid(), polygon,
                         intersection_type_fid=ROUNDABOUT_TYPE if a_kind[g] == AreaKind.ROUNDABOUT else INTERSECTION_TYPE)
        return route, light_ids


# ----------------------------------------------------------------------------------------
# the whole export
# ----------------------------------------------------------------------------------------
def export_scenes(scenes: TensorDictBase, out: str | Path, *, split: str | None = None,
                  location: str = "us-nv-las-vegas-strip", map_version: str = "idol-highway-1",
                  renderer=None, overwrite: bool = False, source: str = "") -> dict:
    """Write ``scenes`` (TensorDict [N], scene contract) in NAVSIM's layout under ``out``:
    ``navsim_logs/<split>/<log>.pkl`` and ``maps/<location>/<map_version>/map.gpkg`` plus
    ``maps/nuplan-maps-v1.0.json``. ``split`` defaults to the scenes' ``meta.split`` name.
    The folder is built under a temporary name and renamed (never half an export); returns
    the export's manifest (also written to ``out/idol_rl_export.json``). With a ``renderer``
    (e.g. :class:`idol_rl.sensors.blobs.SyntheticBlobs`) each scene's current-frame LiDAR
    (PCD) and cameras (JPEG) are rendered into ``sensor_blobs/<split>/`` (:mod:`blobs`)."""
    sensor_blobs = renderer is not None
    require("pyogrio")
    require("shapely")
    if scenes.batch_dims != 1 or scenes.shape[0] == 0:
        raise ValueError(f"export_scenes expects a TensorDict of batch size [N], N >= 1; got {list(scenes.batch_size)}")
    if split is None:
        splits = {Split(int(s)).name.lower() for s in _np(scenes, "meta", "split")}
        if len(splits) != 1:
            raise ValueError(f"the scenes mix the splits {sorted(splits)}; pass split=NAME")
        split = splits.pop()
    builder = MapBuilder()
    logs = []
    with staged_folder(out, overwrite=overwrite, what="NAVSIM export", manifest_name=EXPORT_MANIFEST,
                       payload=("navsim_logs", "maps", "sensor_blobs")) as tmp:
        for i in range(scenes.shape[0]):
            scene = scenes[i]
            origin = scene_origin(i)
            name = log_name(split, int(_np(scene, "meta", "scene_id")))
            route, lights = builder.add_scene(scene, origin)
            frames = scene_frames(scene, name, origin, location, route, lights, TIMESTAMP_US + i * 10**9,
                                  blobs=L.sensors_dir(tmp, split), renderer=renderer)
            atomic_write(L.logs_dir(tmp, split) / f"{name}.pkl", lambda f, fr=frames: pickle.dump(fr, f, protocol=4))
            logs.append(name)
        maps = tmp / "maps"
        write_map(L.map_file(maps, location, map_version), builder.layers())
        atomic_write_text(L.version_file(maps), json.dumps({location: {"version": map_version, "layers": {}}}, indent=2) + "\n")
        manifest = write_manifest(tmp, {"format_version": EXPORT_VERSION, "source": str(source), "split": split,
                                        "num_scenes": int(scenes.shape[0]), "logs": logs, "location": location,
                                        "map_version": map_version, "origin": list(ORIGIN), "spacing_m": SPACING,
                                        "sensor_blobs": bool(sensor_blobs)},
                                        ["navsim_logs", "maps", *(["sensor_blobs"] if sensor_blobs else [])], name=EXPORT_MANIFEST)
    return manifest


