"""nuPlan's vector map as a GeoPackage file: the layers and columns idol-rl writes and reads.

Layer and column names are those nuplan-devkit (v1.2, ``nuplan/common/maps/nuplan_map``)
reads; every feature's id is the layer's FID (GPKGMapsDB reads with ``fid_as_index`` and
mirrors it to a ``fid`` column). Coordinates are metres in a projected frame, the CRS of the
layers equal to the ``projectedCoordSystem`` row of the ``meta`` table (so nuPlan's
``to_crs`` leaves them as they are). A layer in another CRS is refused on read
(:func:`check_crs`): nuPlan reprojects it, idol-rl does not yet.

Written for the lanes and their connectors: ``lanes_polygons`` (lane polygon;
``lane_fid``, ``lane_group_fid``, ``lane_index``, ``speed_limit_mps``), ``lane_connectors``
(its baseline; ``entry_lane_fid``, ``exit_lane_fid``, ``lane_group_connector_fid``,
``speed_limit_mps``, ``traffic_light_stop_line_fids``),
``gen_lane_connectors_scaled_width_polygons`` (connector polygon; ``lane_connector_fid``),
``baseline_paths`` (centrelines; ``lane_fid`` or ``lane_connector_fid``),
``lane_groups_polygons`` (roadblocks), ``lane_group_connectors`` (roadblock connectors;
``from_lane_group_fid``, ``to_lane_group_fid``, ``intersection_fid``), ``intersections``
(``intersection_type_fid``), ``carpark_areas``, ``generic_drivable_areas``,
``road_segments``, ``walkways``, ``crosswalks``, ``stop_polygons``
(``stop_polygon_type_fid``), ``boundaries``.

Not nuPlan (idol-rl's own, optional on read): ``width_m`` on ``lanes_polygons`` and
``lane_connectors``, the corridor width of the scene contract (nuPlan lanes have none; the
reader falls back to polygon area / baseline length).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from idol_rl.worlds.navsim.optional import require

CRS = "EPSG:32611"  # UTM zone 11N, the projected frame of nuPlan's Las Vegas map

_I, _F, _S = "int", "float", "str"

#: layer -> (geometry type, {column: kind}); the columns nuplan-devkit reads
SCHEMA: dict[str, tuple[str, dict[str, str]]] = {
    "lanes_polygons": ("Polygon", {"lane_fid": _I, "lane_group_fid": _I, "lane_index": _I, "speed_limit_mps": _F,
                                   "left_boundary_fid": _I, "right_boundary_fid": _I, "width_m": _F}),
    "lane_connectors": ("LineString", {"entry_lane_fid": _I, "exit_lane_fid": _I, "lane_group_connector_fid": _I,
                                       "speed_limit_mps": _F, "traffic_light_stop_line_fids": _S, "width_m": _F}),
    "gen_lane_connectors_scaled_width_polygons": ("Polygon", {"lane_connector_fid": _I}),
    "baseline_paths": ("LineString", {"lane_fid": _I, "lane_connector_fid": _I}),
    "lane_groups_polygons": ("Polygon", {}),
    "lane_group_connectors": ("Polygon", {"from_lane_group_fid": _I, "to_lane_group_fid": _I, "intersection_fid": _I}),
    "intersections": ("Polygon", {"intersection_type_fid": _I}),
    "carpark_areas": ("Polygon", {}),
    "generic_drivable_areas": ("Polygon", {}),
    "road_segments": ("Polygon", {}),
    "walkways": ("Polygon", {}),
    "crosswalks": ("Polygon", {}),
    "stop_polygons": ("Polygon", {"stop_polygon_type_fid": _I}),
    "boundaries": ("LineString", {"boundary_type_fid": _I}),
}

#: ``intersection_type_fid`` values: 0 an ordinary intersection; 1 (idol-rl's) a roundabout sector
INTERSECTION_TYPE, ROUNDABOUT_TYPE = 0, 1


class MapFileError(FileNotFoundError):
    """A map file is missing, unreadable or lacks a layer or column; the message names the file."""


@dataclass
class Layer:
    """One layer's features: FIDs [N], shapely geometries [N], columns {name: [N]} (NaN where null)."""

    fids: np.ndarray
    geometry: np.ndarray
    columns: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.fids)


def write_map(path: str | os.PathLike, layers: dict[str, Layer]) -> Path:
    """Write ``layers`` (every layer of :data:`SCHEMA`; absent ones are written empty) and the
    ``meta`` table to the GeoPackage ``path``, atomically (a temporary file, then a rename)."""
    raw = require("pyogrio").raw
    shapely = require("shapely")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp.gpkg", dir=path.parent)
    os.close(fd)
    os.unlink(tmp)  # GDAL creates the file itself
    try:
        for name, (geometry_type, columns) in SCHEMA.items():
            layer = layers.get(name) or Layer(np.zeros(0, np.int64), np.zeros(0, object), {})
            unknown = set(layer.columns) - set(columns)
            if unknown:
                raise ValueError(f"map layer '{name}': columns {sorted(unknown)} are not in its schema")
            n = len(layer)
            names, data, masks = ["fid"], [np.asarray(layer.fids, np.int64)], [None]
            for col, kind in columns.items():
                names.append(col)
                values = layer.columns.get(col, np.full(n, np.nan) if kind != _S else np.full(n, "", object))
                if kind == _S:
                    data.append(np.asarray(values, object))
                    masks.append(None)
                    continue
                values = np.asarray(values, np.float64)
                null = ~np.isfinite(values)
                data.append(np.where(null, 0, values).astype(np.int64 if kind == _I else np.float64))
                masks.append(null if null.any() else None)
            wkb = shapely.to_wkb(np.asarray(layer.geometry, object)) if n else np.zeros(0, object)
            raw.write(tmp, wkb, data, names, field_mask=masks, layer=name, driver="GPKG", geometry_type=geometry_type,
                      crs=CRS)
        raw.write(tmp, None, [np.array(["projectedCoordSystem", "idol_rl_writer"], object), np.array([CRS, "idol-rl export"], object)],
                  ["key", "value"], layer="meta", driver="GPKG")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def layer_names(path: str | os.PathLike) -> list[str]:
    """The layers of the GeoPackage ``path`` (MapFileError naming the file when it cannot be read)."""
    pyogrio = require("pyogrio")
    path = Path(path)
    if not path.is_file():
        raise MapFileError(f"map file '{path}' does not exist")
    try:
        return [str(n) for n, _ in pyogrio.list_layers(path)]
    except Exception as err:  # pyogrio raises DataSourceError for a file GDAL cannot open
        raise MapFileError(f"map file '{path}' is not a readable GeoPackage: {err}") from err


def projected_crs(path: str | os.PathLike) -> str | None:
    """The ``projectedCoordSystem`` of the map's ``meta`` table (None without one)."""
    raw = require("pyogrio").raw
    if "meta" not in layer_names(path):
        return None
    _, _, _, (keys, values) = raw.read(path, layer="meta", columns=["key", "value"])
    found = [str(v) for k, v in zip(keys, values, strict=True) if str(k) == "projectedCoordSystem"]
    return found[0] if found else None


def check_crs(path: str | os.PathLike, name: str, crs: str | None) -> None:
    """Refuse a layer whose coordinates are not metres of the map's projected frame: a
    geographic CRS (degrees), or an EPSG code other than the ``meta`` table's. nuPlan's
    GPKGMapsDB reprojects such layers with geopandas ``to_crs``; idol-rl does not reproject
    yet, so it says so instead of reading degrees as metres."""
    if crs is None:
        return
    target = projected_crs(path)
    text = str(crs)
    geographic = text.upper() in ("EPSG:4326", "OGC:CRS84") or (text.startswith("GEOGCS") or "GEOGCRS[" in text[:10])
    other = target is not None and text.upper().startswith("EPSG:") and str(target).upper().startswith("EPSG:") \
        and text.upper() != str(target).upper()
    if geographic or other:
        raise MapFileError(f"map file '{path}': layer '{name}' is in {text}, not in the map's projected frame "
                           f"({target or 'no projectedCoordSystem in meta'}); reprojecting layers is not built yet")


def read_layer(path: str | os.PathLike, name: str, columns: tuple[str, ...] = (), optional: tuple[str, ...] = (),
               bbox: tuple[float, float, float, float] | None = None) -> Layer:
    """Layer ``name`` of the map file ``path`` (features whose envelope meets ``bbox`` =
    (xmin, ymin, xmax, ymax) when given). Every column of ``columns`` must exist; those of
    ``optional`` are read when present. MapFileError names the file, the layer and the column."""
    raw = require("pyogrio").raw
    shapely = require("shapely")
    available = layer_names(path)
    if name not in available:
        raise MapFileError(f"map file '{path}' has no layer '{name}' (it has {sorted(available)}); "
                           "the map is incomplete or not a nuPlan map")
    try:
        meta, fids, geometry, data = raw.read(path, layer=name, return_fids=True, bbox=bbox)
    except Exception as err:
        raise MapFileError(f"map file '{path}': layer '{name}' cannot be read: {err}") from err
    check_crs(path, name, meta.get("crs"))
    fields = [str(f) for f in meta["fields"]]
    missing = [c for c in columns if c not in fields]
    if missing:
        raise MapFileError(f"map file '{path}': layer '{name}' lacks the column(s) {missing} (it has {fields})")
    out = {c: data[fields.index(c)] for c in (*columns, *optional) if c in fields}
    geoms = shapely.from_wkb(geometry) if geometry is not None else np.zeros(len(fids), object)
    return Layer(np.asarray(fids, np.int64), np.asarray(geoms, object), out)
