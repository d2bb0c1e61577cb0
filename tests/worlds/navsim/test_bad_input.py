"""Bad or partial NAVSIM input: a clear error naming the file (and frame, key, id), or with
``on_error="skip"`` a skip that is reported; never a scene with silent zeros, never half a
dataset folder."""

from __future__ import annotations

import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from idol_rl.data.keys import Split
from idol_rl.worlds.navsim import (
    LogError,
    MapDataError,
    MapFileError,
    ReadReport,
    SceneFilter,
    Sizes,
    import_dataset,
    iter_scenes,
)
from idol_rl.worlds.navsim.map_file import SCHEMA, read_layer, write_map

LOG = "idol-test-000001"


@pytest.fixture
def root(exported, tmp_path):
    """A private copy of the export (the tests break it)."""
    src, _ = exported
    dst = tmp_path / "export"
    shutil.copytree(src, dst)
    return dst


def read(root, **kw):
    return list(iter_scenes(root, root / "maps", "test", kw.pop("scene_filter", SceneFilter()), Sizes(), **kw))


def log_path(root, name=LOG):
    return root / "navsim_logs" / "test" / f"{name}.pkl"


def edit_log(root, edit, name=LOG):
    path = log_path(root, name)
    frames = pickle.loads(path.read_bytes())
    edit(frames)
    path.write_bytes(pickle.dumps(frames))


def map_path(root):
    return next((root / "maps").glob("*/*/map.gpkg"))


def test_truncated_log_is_named_or_skipped_and_reported(root, tmp_path):
    path = log_path(root)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(LogError, match=rf"log '{path}' is not a readable log pickle \(truncated"):
        read(root)
    report = ReadReport()
    scenes = read(root, on_error="skip", report=report)
    assert len(scenes) == 2 and report.scenes == 2 and report.logs == 2
    assert [(f, t) for f, t, _ in report.skipped] == [(str(path), None)]
    # a dataset: refused and nothing written; skipped and listed in the manifest
    out = tmp_path / "ds"
    with pytest.raises(LogError, match=str(path)):
        import_dataset(out, root, root / "maps", split=Split.TEST, log_folder="test", scene_filter=SceneFilter())
    assert not out.exists() and not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())
    _, manifest = import_dataset(out, root, root / "maps", split=Split.TEST, log_folder="test", scene_filter=SceneFilter(),
                                 on_error="skip")
    assert manifest["num_scenes"] == 2 and manifest["skipped"][0]["file"] == str(path)
    assert manifest["log_names"] == ["idol-test-000000", "idol-test-000002"]


class _Payload:
    """Stands for what a hostile pickle could name: any importable callable. (exec, not print:
    a process where Ray was started has builtins.print replaced by Ray's safe_print.)"""

    def __reduce__(self):
        return (exec, ("print('a log pickle ran code')",))


def test_a_log_naming_other_globals_is_refused_unrun(root, capsys):
    """Logs are read with a restricted unpickler: numpy arrays and containers, nothing that a
    pickle could call (the exporter's own logs read back, as the round-trip tests show)."""
    edit_log(root, lambda fr: fr[0].__setitem__("extra", _Payload()))
    with pytest.raises(LogError, match=rf"log '{log_path(root)}' is not a NAVSIM log pickle: it names builtins.exec"):
        read(root)
    assert "ran code" not in capsys.readouterr().out
    # numpy arrays in any pickle protocol are log data
    frames = pickle.loads(log_path(root).read_bytes())
    frames[0].pop("extra")
    frames[0]["ego2global_translation"] = np.asarray(frames[0]["ego2global_translation"], dtype=np.float64)
    for protocol in (2, 4, 5):
        log_path(root).write_bytes(pickle.dumps(frames, protocol=protocol))
        assert len(read(root)) == 3


def test_missing_log_and_folder_are_named(root):
    with pytest.raises(LogError, match=r"lacks 1 log\(s\) the scene filter lists, e.g. '.*nowhere.pkl'"):
        read(root, scene_filter=SceneFilter(log_names=[LOG, "nowhere"]))
    assert len(read(root, scene_filter=SceneFilter(log_names=[LOG]))) == 1
    with pytest.raises(LogError, match=r"log folder '.*navsim_logs/mini' does not exist"):
        list(iter_scenes(root, root / "maps", "mini", SceneFilter(), Sizes()))


@pytest.mark.parametrize("edit, named", [
    (lambda fr: fr[5].pop("ego_dynamic_state"), r"frame 5 \(token '[0-9a-f]{16}'\): lacks the key\(s\) \['ego_dynamic_state'\]"),
    (lambda fr: fr[2]["anns"].pop("track_tokens"), r"frame 2 .*'anns' lacks the key\(s\) \['track_tokens'\]"),
    (lambda fr: fr[0].__setitem__("ego2global_translation", [1.0, np.nan, 0.0]), r"frame 0 .*'ego2global_translation' must be \[3\] finite"),
    (lambda fr: fr[4]["anns"]["gt_names"].__setitem__(0, "spaceship"), r"frame 4 .*unknown types \['spaceship'\]"),
    (lambda fr: fr[4]["anns"].__setitem__("gt_boxes", np.zeros((len(fr[4]["anns"]["gt_names"]), 6))), r"frame 4 .*'anns.gt_boxes' has shape \[\d+, 6\], expected \[\d+, 7\]"),
])
def test_malformed_frames_are_named(root, edit, named):
    edit_log(root, edit)
    with pytest.raises(LogError, match=rf"log '{log_path(root)}', {named}"):
        read(root)


def test_unknown_light_connector_names_the_map(root):
    def edit(frames):
        for f in frames[3:]:
            f["traffic_lights"] = [("987654321", True)]
    edit_log(root, edit, name="idol-test-000000")
    with pytest.raises(MapDataError, match=rf"scene [0-9a-f]{{16}}: traffic light on lane connector '987654321', which map file "
                                           rf"'{map_path(root)}' lacks"):
        read(root)


def test_missing_map_layer_column_and_file_are_named(root, monkeypatch):
    path = map_path(root)
    layers = {name: read_layer(path, name, optional=tuple(cols)) for name, (_, cols) in SCHEMA.items()}
    monkeypatch.delitem(SCHEMA, "baseline_paths")
    write_map(path, layers)
    monkeypatch.undo()
    with pytest.raises(MapFileError, match=rf"map file '{path}' has no layer 'baseline_paths'"):
        read(root)
    path.write_bytes(b"not a geopackage at all")
    with pytest.raises(MapFileError, match=rf"map file '{path}' is not a readable GeoPackage"):
        read(root)
    shutil.rmtree(path.parent)
    (root / "maps" / "nuplan-maps-v1.0.json").unlink()
    with pytest.raises(MapFileError, match=r"no map for location 'us-nv-las-vegas-strip'"):
        read(root)
    report = ReadReport()
    assert read(root, on_error="skip", report=report) == [] and len(report.skipped) == 3


def test_scene_without_route_is_dropped_or_named(root):
    def edit(frames):
        for f in frames:
            f["roadblock_ids"] = []
    edit_log(root, edit)
    assert len(read(root)) == 2  # has_route (NAVSIM's default) drops it
    with pytest.raises(MapDataError, match=r"none of the route's 0 roadblocks"):
        read(root, scene_filter=SceneFilter(has_route=False))


def test_missing_optional_package_is_named():
    """Without pyogrio the package imports, and reading or writing a map says what to install."""
    code = ("import sys; sys.modules['pyogrio'] = None\n"
            "import idol_rl.worlds.navsim as n\n"
            "try:\n    n.map_file.layer_names('x.gpkg')\n"
            "except ImportError as e:\n    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "needs the package 'pyogrio'" in out and "pip install 'idol-rl[navsim]'" in out


def test_missing_sensor_files_are_named_or_skipped(root):
    """sensors="require": the current frame's LiDAR and three front camera files must exist
    (an export writes them only with sensor_blobs); a log whose files are all there is read,
    the others skipped and named."""
    from idol_rl.worlds.navsim.sensors import SensorFileError, sensor_files

    blobs = root / "sensor_blobs" / "test"
    with pytest.raises(SensorFileError, match=rf"scene [0-9a-f]{{16}}: 4 sensor file\(s\) missing or empty under '{blobs}', "
                                              r"first: frame [0-9a-f]{16} lidar '.*MergedPointCloud/[0-9a-f]{16}\.pcd'"):
        read(root, sensors="require")
    assert len(read(root)) == 3  # sensors="ignore" (the default) does not look
    frames = pickle.loads(log_path(root, "idol-test-000000").read_bytes())
    files = sensor_files(frames)
    assert [f[1] for f in files] == ["lidar", "CAM_L0", "CAM_F0", "CAM_R0"]
    for _, _, rel in files:
        (blobs / rel).parent.mkdir(parents=True, exist_ok=True)
        (blobs / rel).write_bytes(b"x")
    (blobs / files[-1][2]).write_bytes(b"")  # an empty file counts as missing
    with pytest.raises(SensorFileError, match=rf"1 sensor file\(s\) missing or empty .*'{blobs / files[-1][2]}'"):
        read(root, sensors="require", scene_filter=SceneFilter(log_names=["idol-test-000000"]))
    (blobs / files[-1][2]).write_bytes(b"x")
    report = ReadReport()
    assert len(read(root, sensors="require", on_error="skip", report=report)) == 1
    assert [Path(f).stem for f, _, _ in report.skipped] == [LOG, "idol-test-000002"]


def test_layers_in_degrees_are_refused_not_read_as_metres(root, tmp_path):
    from idol_rl.worlds.navsim.map_file import check_crs, projected_crs

    path = map_path(root)
    assert projected_crs(path) == "EPSG:32611"
    check_crs(path, "lanes_polygons", "EPSG:32611")
    check_crs(path, "lanes_polygons", None)
    for crs in ("EPSG:4326", "EPSG:32617"):
        with pytest.raises(MapFileError, match=rf"map file '{path}': layer 'lanes_polygons' is in {crs}, not in the map's "
                                               r"projected frame \(EPSG:32611\)"):
            check_crs(path, "lanes_polygons", crs)
