"""Fixtures of the NAVSIM world's tests: a few highway scenes, exported in NAVSIM's layout by
the tests themselves (no download, no nuplan-devkit), and read back."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("pyogrio", reason="the NAVSIM world's GeoPackage maps need the optional group: pip install 'idol-rl[navsim]'")


@pytest.fixture(scope="session")
def highway_scenes():
    """Three test-split highway scenes: an intersection (lane connectors, signals), a
    roundabout (roundabout sectors, curved lanes) and dense highway traffic (32 objects)."""
    from idol_rl.data.keys import Family, Split
    from idol_rl.worlds.highway import generate_scene

    families = [Family.INTERSECTION, Family.ROUNDABOUT, Family.HIGHWAY_DENSE]
    scenes = torch.stack([generate_scene(i, Split.TEST, seed=5, families=[f]) for i, f in enumerate(families)])
    scenes["meta", "scene_id"] = torch.arange(len(families))
    return scenes


@pytest.fixture(scope="session")
def exported(highway_scenes, tmp_path_factory):
    """``highway_scenes`` written by export_scenes: (export root, manifest)."""
    from idol_rl.worlds.navsim import export_scenes

    root = tmp_path_factory.mktemp("navsim") / "export"
    return root, export_scenes(highway_scenes, root)


@pytest.fixture(scope="session")
def read_back(exported):
    """The exported scenes read back by the NAVSIM world (TensorDict [3])."""
    from idol_rl.worlds.navsim import SceneFilter, Sizes, iter_scenes

    root, _ = exported
    return torch.stack([td for _, td in iter_scenes(root, root / "maps", "test", SceneFilter(), Sizes())])
