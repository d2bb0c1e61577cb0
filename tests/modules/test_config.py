"""Model configurations: strict loading, cross-field checks, and every key is read."""

from __future__ import annotations

import copy
import dataclasses

import pytest
import timm
import torch

from idol_rl.modules import IDOLPlanner, ModelConfig, ModelConfigError, load_model_config, model_config_dir
from tests.modules.helpers import arc_anchors, make_obs

PAPER_PARAMETERS = 69.36e6


def leaf_paths(obj, prefix="") -> list[str]:
    """Dotted paths of every leaf field of a (nested) config dataclass."""
    out = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            out += leaf_paths(value, path + ".")
        else:
            out.append(path)
    return out


def set_path(cfg: ModelConfig, path: str, value) -> None:
    *parents, leaf = path.split(".")
    obj = cfg
    for p in parents:
        obj = getattr(obj, p)
    setattr(obj, leaf, value)


def test_shipped_configs_load():
    names = sorted(p.stem for p in model_config_dir().glob("*.yaml"))
    assert {"idol_paper", "idol_small", "idol_paper_v2"} <= set(names)
    for name in names:
        assert isinstance(load_model_config(name), ModelConfig)


def test_unknown_key_is_an_error(tmp_path):
    text = (model_config_dir() / "idol_small.yaml").read_text() + "\nnot_a_key: 3\n"
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ModelConfigError, match="not_a_key"):
        load_model_config(path)
    with pytest.raises(ModelConfigError, match="hiden"):
        load_model_config("idol_small", ["idm.hiden=3"])


def test_missing_key_is_an_error(tmp_path):
    lines = [ln for ln in (model_config_dir() / "idol_small.yaml").read_text().splitlines() if not ln.startswith("dropout:")]
    path = tmp_path / "short.yaml"
    path.write_text("\n".join(lines))
    with pytest.raises(ModelConfigError, match="dropout"):
        load_model_config(path)


def test_unknown_name_lists_known_ones():
    with pytest.raises(FileNotFoundError, match="idol_small"):
        load_model_config("idol_huge")


@pytest.mark.parametrize("overrides, match", [
    (["idm.enabled=false"], "refinement.iterations"),
    (["refinement.iterations=0"], "idm.enabled"),
    (["refinement.spatial_branch=false", "refinement.global_branch=false"], "both false"),
    (["idm.frames=3"], "idm.frames"),
    (["world_model.steps=3"], "world_model.steps"),
    (["world_model.steps=2", "idm.frames=4"], "idm.frames=4"),
    (["idm.transition=idk"], "idm.transition"),
    (["refinement.global_fusion=film"], "global_fusion"),
    (["reward.candidates=both"], "reward.candidates"),
    (["reward.metric_set=v3"], "metric_set"),
    (["reward.metric_set=v2"], "comfort"),  # v1 score weights name a metric v2 has no head for
    (["backbone.lidar_size=[64,32]"], "square"),
    (["backbone.camera_size=[30,128]"], "divisible"),
    (["d_model=30"], "divisible"),
    (["geometry.bev_x_range_m=[5,1]"], "bev_x_range_m"),
])
def test_inconsistent_switches_are_errors(overrides, match):
    with pytest.raises(ModelConfigError, match=match):
        load_model_config("idol_small", overrides)


def test_paper_parameter_count_within_five_percent():
    planner = IDOLPlanner.from_config("idol_paper", anchors=arc_anchors(256))
    total = planner.parameter_counts()["total"]
    print(f"idol_paper parameters: {total / 1e6:.2f} M (paper {PAPER_PARAMETERS / 1e6:.2f} M)")
    assert abs(total / PAPER_PARAMETERS - 1) < 0.05
    assert planner.config.d_model == 256 and planner.anchors.shape == (256, 8, 3) and planner.grid == 8
    assert planner.config.refinement.iterations == 2 and planner.config.backbone.architecture == "resnet34"
    v2 = IDOLPlanner.from_config("idol_paper_v2", anchors=arc_anchors(256)).parameter_counts()["total"]
    assert abs(v2 / PAPER_PARAMETERS - 1) < 0.05  # four more sub-metric heads


def _mutations(tmp_path) -> dict[str, object]:
    """One changed value per leaf key of idol_small (dependent switches changed together)."""
    weights = tmp_path / "resnet.pt"
    torch.manual_seed(123)
    net = timm.create_model("resnet18", pretrained=False, num_classes=0, channels=(16, 32, 64, 128))
    torch.save(net.state_dict(), weights)
    return {
        "num_anchors": 8, "d_model": 48, "dropout": 0.3,
        "geometry.lidar_range_m": 40.0, "geometry.lidar_center_x_m": 8.0, "geometry.bev_x_range_m": [-16.0, 16.0], "geometry.bev_y_range_m": [-16.0, 16.0],
        "geometry.bev_size": [16, 32],
        "backbone.architecture": "resnet34", "backbone.channels": [16, 32, 64, 64],
        "backbone.output_stride": 16, "backbone.camera_size": [64, 256], "backbone.lidar_size": [128, 128],
        "backbone.camera_anchors": [2, 8], "backbone.lidar_anchors": [4, 4], "backbone.fusion_layers": 2,
        "backbone.fusion_heads": 2, "backbone.fusion_mlp_ratio": 4, "backbone.camera_weights": str(weights),
        "backbone.lidar_weights": str(weights),
        "ego_encoder.hidden": 48,
        "anchor_encoder.hidden": 48, "anchor_encoder.attention_layers": 0, "anchor_encoder.heads": 2,
        "anchor_encoder.ffn": 96, "anchor_encoder.position_scale_m": 10.0,
        "ego_query.hidden": 48,
        "world_model.steps": 2, "world_model.layers": 2, "world_model.heads": 2, "world_model.ffn": 96,
        "idm.enabled": {"idm.enabled": False, "refinement.iterations": 0}, "idm.frames": 4,
        "idm.transition": "latent_difference", "idm.hidden": 96, "idm.residual_blocks": 2,
        "refinement.iterations": 3, "refinement.heads": 2, "refinement.spatial_branch": False,
        "refinement.global_branch": False, "refinement.global_fusion": "additive",
        "planning.layers": 2, "planning.heads": 2, "planning.ffn": 96, "planning.hidden": 48,
        "reward.candidates": "candidate", "reward.eval_candidates": "candidate",
        "reward.metric_set": {"reward.metric_set": "v2", "reward.score.sum": {"ttc": 7.0, "ep": 7.0, "lk": 3.0}},
        "reward.conv_channels": 24, "reward.conv_layers": 2, "reward.hidden": 48, "reward.path_features": "latent",
        "reward.path_tracking": False,
        "reward.path_far_read_m": 8.0,
        "reward.score.imitation": 1.0, "reward.score.log": {"nc": 2.0}, "reward.score.sum_weight": 3.0,
        "reward.score.sum": {"ttc": 1.0, "ep": 9.0, "comfort": 2.0},
        "reward.score.selection": 0.0,
        "bev_decoder.channels": [16],
    }


def _build(cfg: ModelConfig) -> IDOLPlanner:
    torch.manual_seed(0)
    return IDOLPlanner.from_config(cfg, anchors=arc_anchors(cfg.num_anchors))


def _outputs(planner: IDOLPlanner, train: bool):
    planner.train(train)
    torch.manual_seed(1)
    with torch.no_grad():
        return planner(make_obs(planner.config, 2)).select("plan")


def _same_parameters(a: IDOLPlanner, b: IDOLPlanner) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(sa[k].shape == sb[k].shape and torch.equal(sa[k], sb[k]) for k in sa)


def _same_outputs(a, b) -> bool:
    keys = set(a.keys(True, True))
    return keys == set(b.keys(True, True)) and all(
        a.get(k).shape == b.get(k).shape and torch.equal(a.get(k), b.get(k)) for k in keys)


def test_every_key_is_read(tmp_path):
    """Changing any one key of idol_small changes the built model or its output."""
    base = load_model_config("idol_small")
    mutations = _mutations(tmp_path)
    assert set(mutations) == set(leaf_paths(base)), "every config key needs a mutation here"
    ref = _build(base)
    ref_out = {train: _outputs(ref, train) for train in (False, True)}
    unread = []
    for path, value in mutations.items():
        cfg = copy.deepcopy(base)
        for p, v in (value.items() if isinstance(value, dict) and "." in next(iter(value)) else [(path, value)]):
            set_path(cfg, p, v)
        planner = _build(cfg)
        if not _same_parameters(ref, planner):
            continue
        # dropout only acts in training, eval_candidates only in eval: compare in both modes
        if all(_same_outputs(ref_out[train], _outputs(planner, train)) for train in (False, True)):
            unread.append(path)
    assert not unread, f"keys that change nothing: {unread}"


def test_backbone_must_be_a_timm_resnet():
    with pytest.raises(ValueError, match="backbone.architecture='convnext_tiny' must be a timm ResNet"):
        IDOLPlanner.from_config("idol_small", anchors=arc_anchors(16), overrides=["backbone.architecture=convnext_tiny"])


def test_v2_config_has_v2_heads_and_hydra_weights():
    cfg = load_model_config("idol_paper_v2")
    assert cfg.reward.metric_set == "v2"
    assert cfg.reward.score.imitation == 0.03 and cfg.reward.score.sum_weight == 6.0
    assert dict(cfg.reward.score.log) == {"tlc": 0.1, "nc": 0.1, "dac": 0.9, "ddc": 0.2}
    assert dict(cfg.reward.score.sum) == {"ttc": 7.0, "ep": 7.0, "lk": 3.0}


def test_from_config_accepts_mapping_and_anchor_file(tmp_path):
    from omegaconf import OmegaConf

    data = OmegaConf.to_container(OmegaConf.load(model_config_dir() / "idol_small.yaml"))
    path = tmp_path / "anchors.pt"
    torch.save(arc_anchors(16), path)
    planner = IDOLPlanner.from_config(data, anchors=path)
    assert torch.equal(planner.anchors, arc_anchors(16))
    with pytest.raises(ValueError, match="K=8"):
        IDOLPlanner.from_config(data, anchors=arc_anchors(8))
    torch.save({"anchors": arc_anchors(16)}, path)  # a dict is read as an `idol-rl anchors` file: its manifest is checked
    with pytest.raises(ValueError, match="anchors.pt' is not an anchor file: expected the entries 'anchors' and 'manifest'"):
        IDOLPlanner.from_config(data, anchors=path)
