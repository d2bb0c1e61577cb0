"""A tiny planner and a feature cache at idol_small sizes for the collector tests."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="session")
def small_feature_dataset(small_dataset, tmp_path_factory):
    """A copy of the shared 24-scene dataset with its feature cache at idol_small sizes (path)."""
    import shutil

    from idol_rl.sensors import build_feature_cache
    from idol_rl.trainers.common import small_sensor_config

    path = tmp_path_factory.mktemp("collector_data") / "train"
    shutil.copytree(small_dataset[0], path)  # the shared fixture's folder stays without features
    build_feature_cache(path, small_sensor_config())
    return path


@pytest.fixture(scope="session")
def small_planner_and_features(small_feature_dataset):
    from idol_rl.modules import IDOLPlanner
    from idol_rl.sensors import load_features

    features = load_features(small_feature_dataset)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    anchors = torch.cumsum(torch.rand(16, 8, 3, generator=gen) * torch.tensor([2.0, 0.1, 0.01]), 1)
    return IDOLPlanner.from_config("idol_small", anchors=anchors), features
