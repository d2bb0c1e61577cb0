"""``idol-rl features`` on each backend (issue 16): the feature cache rendered in shards on
Ray is the local one, file for file; an interrupted render continues from its finished shards."""

from __future__ import annotations

import json

import pytest
import torch

from idol_rl.cli import main
from idol_rl.data import save_scenes
from idol_rl.sensors import build_feature_cache, load_features
from idol_rl.sensors import features as F
from tests.sensors.test_features import OVERRIDES, SMALL

pytestmark = pytest.mark.timeout(300)


@pytest.fixture
def datasets(tmp_path, scene, known_scene, empty_scene):
    scenes = torch.stack([scene, known_scene, empty_scene, known_scene] * 2)  # 8 scenes
    return [save_scenes(scenes, tmp_path / name, {"world": "highway", "split": "train", "seed": 5}) for name in ("a", "b")]


def assert_same_features(got, want) -> None:
    a, b = (json.loads((d / "features" / "manifest.json").read_text()) for d in (got, want))
    assert a["files"] == b["files"] and a["keys"] == b["keys"]
    x, y = load_features(got, SMALL, verify=True), load_features(want, SMALL)
    for key in x.keys(include_nested=True, leaves_only=True):
        assert torch.equal(x[key], y[key]), key
    assert sorted(p.name for p in got.iterdir()) == sorted(p.name for p in want.iterdir())  # no shard store left


def test_cli_features_on_ray_give_the_local_cache(datasets, capsys, local_ray):
    local, ray = datasets
    build_feature_cache(local, SMALL)  # this process, one shard
    assert main(["features", f"dataset={ray}", *OVERRIDES, "backend=ray", "workers=2", "shard_size=3", "progress=false"]) == 0
    assert "rendered 8 scenes" in capsys.readouterr().out
    assert_same_features(ray, local)


def test_interrupted_render_continues_from_its_finished_shards(datasets, monkeypatch, capsys):
    reference, ds = datasets
    build_feature_cache(reference, SMALL)
    real, rendered = F.render_features, []

    def crash_at_fifth(scene, cfg, timings=None):
        rendered.append(1)
        if len(rendered) == 5:
            raise KeyboardInterrupt
        return real(scene, cfg, timings)

    monkeypatch.setattr(F, "render_features", crash_at_fifth)
    with pytest.raises(KeyboardInterrupt):
        build_feature_cache(ds, SMALL, shard_size=2)
    assert sorted(p.name for p in (ds / ".features.shards").iterdir()) == ["inputs.json", "shard_00000", "shard_00001"]
    assert not (ds / "features").exists()
    rendered.clear()
    monkeypatch.setattr(F, "render_features", lambda *a, **kw: rendered.append(1) or real(*a, **kw))
    build_feature_cache(ds, SMALL, shard_size=2)
    assert len(rendered) == 4  # scenes 4-7 only
    assert_same_features(ds, reference)
    assert main(["features", f"dataset={ds}", *OVERRIDES, "shard_size=0"]) == 1
    assert "key 'shard_size' must be >= 1, got 0" in capsys.readouterr().err
