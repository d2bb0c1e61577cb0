"""A nuPlan GeoPackage map, loaded once per location, cropped around each scene into the
scene contract's map, light and route arrays.

What is read (see :mod:`idol_rl.worlds.navsim.map_file` for the layers):

* lane segments: the ``baseline_paths`` of lanes (``LaneKind.LANE``) and lane connectors
  (``LaneKind.CONNECTOR``), densified to ``point_spacing``, cut by :mod:`crop`; one
  ``lane_id`` per nuPlan lane / connector (numbered by FID order); width ``width_m`` when the
  map has it, else the lane polygon's area over the baseline's length (nuPlan lanes have no
  width; the scorer's corridors are then of the lane's mean width, not its true polygon);
  speed limit ``speed_limit_mps``, else 15 m/s (PDM-Closed's fallback target velocity);
  ``lane_on_route``: the lane's roadblock (``lane_group_fid`` / ``lane_group_connector_fid``)
  is in the current frame's ``roadblock_ids`` (NAVSIM: the interior edges of the route's
  roadblocks, ``MetricCacheProcessor._load_route_dicts``).
* areas: ``intersections`` (``intersection_type_fid`` 1: a roundabout sector, else an
  intersection), ``carpark_areas``, ``generic_drivable_areas`` and ``road_segments`` (the
  last three as ``AreaKind.CARPARK``: drivable, not an intersection; nuPlan's drivable area
  is the union of these four layers).
* lights: every lane connector named in ``traffic_lights`` of the frames at t = 0 .. 5.0 s,
  with its polygon from ``gen_lane_connectors_scaled_width_polygons``; red at a frame when
  listed red there (NAVSIM's TrafficLightStatusData: listed and not red is green, not
  listed is no signal); ``on_route`` as for lanes. The scorer's red-light polygons are the
  on-route red ones, as PDMObservation keeps only connectors of the route's lanes.
* route: :mod:`route` over the route's lanes and connectors (all of them, not only those in
  the crop).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from idol_rl.data import keys as K
from idol_rl.data.keys import AreaKind, LaneKind
from idol_rl.worlds.navsim import layout as L
from idol_rl.worlds.navsim.crop import Box, densify, parts, pieces, ring
from idol_rl.worlds.navsim.map_file import ROUNDABOUT_TYPE, MapFileError, read_layer
from idol_rl.worlds.navsim.optional import require
from idol_rl.worlds.navsim.route import route_arrays

FALLBACK_SPEED_LIMIT = 15.0  # m/s, PDM-Closed's fallback_target_velocity


class MapDataError(ValueError):
    """A scene needs something its map lacks (a light's connector, a route lane); names the file and id."""


@dataclass(frozen=True)
class Sizes:
    """Array sizes and crop of the map entries (the ``world.scene`` block of configs/world/navsim.yaml)."""

    max_objects: int = 32
    max_lane_segments: int = 256
    segment_points: int = 41
    point_spacing: float = 0.5
    max_areas: int = 24
    area_vertices: int = 64
    max_lights: int = 12
    route_points: int = 640
    route_behind: float = 30.0
    map_behind: float = 60.0
    map_ahead: float = 200.0
    map_side: float = 100.0


@dataclass
class Lane:
    fid: int
    kind: LaneKind
    group: int
    points: np.ndarray  # [N, 2] global baseline (float64)
    width: float
    speed_limit: float


def find_map(maps_root: str | Path, location: str) -> Path:
    """``<maps_root>/<location>/<version>/map.gpkg``, the version from ``nuplan-maps-v1.0.json``
    when present, else the one version folder there is (MapFileError naming what is missing)."""
    maps_root = Path(maps_root)
    version_file = L.version_file(maps_root)
    if version_file.is_file():
        import json

        try:
            versions = json.loads(version_file.read_text())
            version = versions[location]["version"]
        except (ValueError, KeyError, TypeError) as err:
            raise MapFileError(f"'{version_file}' names no version for the map location '{location}' ({err!r})") from err
        return L.map_file(maps_root, location, version)
    folder = maps_root / location
    found = sorted(folder.glob("*/map.gpkg")) if folder.is_dir() else []
    if len(found) != 1:
        raise MapFileError(f"no map for location '{location}': '{version_file}' is missing and '{folder}' holds "
                           f"{len(found)} '<version>/map.gpkg' files (expected one)")
    return found[0]


class NavsimMap:
    """One location's map (global frame), indexed for cropping."""

    def __init__(self, path: str | Path):
        shapely = require("shapely")
        self.path = Path(path)
        lanes = read_layer(self.path, "lanes_polygons", ("lane_group_fid", "speed_limit_mps"), optional=("width_m",))
        conns = read_layer(self.path, "lane_connectors", ("lane_group_connector_fid", "speed_limit_mps"), optional=("width_m",))
        conn_polys = read_layer(self.path, "gen_lane_connectors_scaled_width_polygons", ("lane_connector_fid",))
        baselines = read_layer(self.path, "baseline_paths", ("lane_fid", "lane_connector_fid"))
        self.connector_polygon = {int(f): g for f, g in zip(conn_polys.columns["lane_connector_fid"], conn_polys.geometry,
                                                            strict=True)}
        lane_line = {int(f): g for f, g in zip(baselines.columns["lane_fid"], baselines.geometry, strict=True) if np.isfinite(f)}
        conn_line = {int(f): g for f, g in zip(baselines.columns["lane_connector_fid"], baselines.geometry, strict=True)
                     if np.isfinite(f)}
        self.lanes: list[Lane] = []
        self.connector_group: dict[int, int] = {}

        def add(layer, kind, lines, polygon_of, group_col):
            widths = layer.columns.get("width_m", np.full(len(layer), np.nan))
            for i, fid in enumerate(layer.fids):
                fid = int(fid)
                group = layer.columns[group_col][i]
                if kind == LaneKind.CONNECTOR and np.isfinite(group):
                    self.connector_group[fid] = int(group)
                line = lines.get(fid)
                if line is None or line.is_empty:
                    continue  # a connector with a polygon only (a light's), or a lane without a baseline
                if line.geom_type == "MultiLineString":
                    line = shapely.line_merge(line)
                if line.geom_type != "LineString":
                    raise MapFileError(f"map file '{self.path}': the baseline of {kind.name.lower()} {fid} is a "
                                       f"{line.geom_type} that does not merge into one line")
                width = float(widths[i])
                if not np.isfinite(width):
                    poly = polygon_of(i, fid)
                    width = float(poly.area / max(line.length, 1e-6)) if poly is not None else float("nan")
                if not np.isfinite(width) or not np.isfinite(group):
                    raise MapFileError(f"map file '{self.path}': {kind.name.lower()} {fid} has no width (no width_m, no "
                                       "polygon) or no roadblock id")
                limit = float(layer.columns["speed_limit_mps"][i])
                self.lanes.append(Lane(fid, kind, int(group), np.asarray(line.coords, np.float64)[:, :2], width,
                                       limit if np.isfinite(limit) and limit > 0 else FALLBACK_SPEED_LIMIT))

        add(lanes, LaneKind.LANE, lane_line, lambda i, fid: lanes.geometry[i], "lane_group_fid")
        add(conns, LaneKind.CONNECTOR, conn_line, lambda i, fid: self.connector_polygon.get(fid), "lane_group_connector_fid")
        self.lanes.sort(key=lambda lane: lane.fid)
        self.lane_tree = shapely.STRtree([shapely.LineString(lane.points) for lane in self.lanes])
        self.areas: list[tuple[object, AreaKind, int]] = []
        inter = read_layer(self.path, "intersections", optional=("intersection_type_fid",))
        types = inter.columns.get("intersection_type_fid", np.zeros(len(inter)))
        for fid, geom, t in zip(inter.fids, inter.geometry, types, strict=True):
            kind = AreaKind.ROUNDABOUT if np.isfinite(t) and int(t) == ROUNDABOUT_TYPE else AreaKind.INTERSECTION
            self.areas += [(p, kind, int(fid)) for p in parts(geom)]
        for name in ("carpark_areas", "generic_drivable_areas", "road_segments"):
            layer = read_layer(self.path, name)
            self.areas += [(p, AreaKind.CARPARK, int(fid)) for fid, g in zip(layer.fids, layer.geometry, strict=True)
                           for p in parts(g)]
        self.area_tree = shapely.STRtree([a[0] for a in self.areas])

    # ------------------------------------------------------------------------------
    def crop(self, origin: np.ndarray, route_ids: set[str], lights: list[tuple[str, list[bool | None]]], sizes: Sizes,
             where: str) -> dict[str, np.ndarray]:
        """The ``world.map``, ``world.lights`` and ``world.route`` arrays (float64 / bool /
        int64; dotted keys) around ``origin`` (the current global rear-axle pose).
        ``lights``: (connector id, red at t = 0, 0.5, .., 5.0 s) in order of appearance.
        Raises MapDataError (prefixed ``where``) when an array overflows or a light's
        connector is not in the map."""
        shapely = require("shapely")
        box = Box(sizes.map_behind, sizes.map_ahead, sizes.map_side)
        box_world = shapely.Polygon(L.from_frame(box.corners(), origin))
        out: dict[str, np.ndarray] = {}
        # --- lanes ------------------------------------------------------------------
        S, P = sizes.max_lane_segments, sizes.segment_points
        seg = {"lane_centerline": np.zeros((S, P, 2)), "lane_point_valid": np.zeros((S, P), bool), "lane_width": np.zeros(S),
               "lane_id": np.full(S, -1, np.int64), "lane_kind": np.zeros(S, np.int64), "lane_on_route": np.zeros(S, bool),
               "lane_speed_limit": np.zeros(S), "lane_valid": np.zeros(S, bool)}
        n = 0
        hits = sorted(int(i) for i in self.lane_tree.query(box_world))
        for lane_id, i in enumerate(hits):
            lane = self.lanes[i]
            local = densify(L.to_frame(lane.points, origin), sizes.point_spacing)
            for piece in pieces(local, box, P):
                if n >= S:
                    raise MapDataError(f"{where}: more than max_lane_segments={S} lane segments in the map crop; "
                                       "raise world.scene.max_lane_segments")
                seg["lane_centerline"][n, : len(piece)] = piece
                seg["lane_point_valid"][n, : len(piece)] = True
                seg["lane_width"][n] = lane.width
                seg["lane_id"][n] = lane_id
                seg["lane_kind"][n] = int(lane.kind)
                seg["lane_on_route"][n] = str(lane.group) in route_ids
                seg["lane_speed_limit"][n] = lane.speed_limit
                seg["lane_valid"][n] = True
                n += 1
        out.update({f"world.map.{k}": v for k, v in seg.items()})
        # --- areas ------------------------------------------------------------------
        G, V = sizes.max_areas, sizes.area_vertices
        area = {"area_polygon": np.zeros((G, V, 2)), "area_vertex_valid": np.zeros((G, V), bool),
                "area_kind": np.zeros(G, np.int64), "area_valid": np.zeros(G, bool)}
        hits = [int(i) for i in self.area_tree.query(box_world, predicate="intersects")]
        if len(hits) > G:
            raise MapDataError(f"{where}: {len(hits)} area polygons meet the map crop, more than max_areas={G}; "
                               "raise world.scene.max_areas")
        for g, i in enumerate(sorted(hits)):
            polygon, kind, _ = self.areas[i]
            pts = ring(shapely.Polygon(L.to_frame(np.asarray(polygon.exterior.coords), origin)), V)
            area["area_polygon"][g, : len(pts)] = pts
            area["area_vertex_valid"][g, : len(pts)] = True
            area["area_kind"][g] = int(kind)
            area["area_valid"][g] = True
        out.update({f"world.map.{k}": v for k, v in area.items()})
        # --- lights -----------------------------------------------------------------
        C = sizes.max_lights
        light = {"polygon": np.zeros((C, V, 2)), "vertex_valid": np.zeros((C, V), bool),
                 "red": np.zeros((C, K.NUM_LIGHT_STEPS), bool), "on_route": np.zeros(C, bool), "valid": np.zeros(C, bool)}
        q = 0
        for conn_id, red in lights:
            try:
                polygon = self.connector_polygon[int(conn_id)]
            except (KeyError, ValueError):
                raise MapDataError(f"{where}: traffic light on lane connector {conn_id!r}, which map file '{self.path}' "
                                   "lacks (no row in gen_lane_connectors_scaled_width_polygons)") from None
            if not polygon.intersects(box_world):
                continue
            if q >= C:
                raise MapDataError(f"{where}: more than max_lights={C} signalised connectors in the map crop; "
                                   "raise world.scene.max_lights")
            pts = ring(shapely.Polygon(L.to_frame(np.asarray(polygon.exterior.coords), origin)), V)
            light["polygon"][q, : len(pts)] = pts
            light["vertex_valid"][q, : len(pts)] = True
            light["red"][q] = [bool(r) for r in red]
            light["on_route"][q] = str(self.connector_group.get(int(conn_id))) in route_ids
            light["valid"][q] = True
            q += 1
        out.update({f"world.lights.{k}": v for k, v in light.items()})
        # --- route ------------------------------------------------------------------
        on_route = [lane for lane in self.lanes if str(lane.group) in route_ids]
        lines = [densify(L.to_frame(lane.points, origin), sizes.point_spacing) for lane in on_route]
        route = route_arrays(lines, [lane.width for lane in on_route], [lane.speed_limit for lane in on_route], points=sizes.route_points,
                             behind=sizes.route_behind, spacing=sizes.point_spacing)
        if route is None:
            raise MapDataError(f"{where}: none of the route's {len(route_ids)} roadblocks ({len(on_route)} lanes in map file "
                               f"'{self.path}') has a lane within 10 m of the ego: no route centreline")
        out.update({f"world.route.{k}": v for k, v in route.items()})
        return out
