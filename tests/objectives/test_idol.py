import dataclasses
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from idol_rl.data.keys import METRICS_V1
from idol_rl.objectives import DEFAULT_WEIGHTS, TERMS, IDOLLoss, total_loss
from idol_rl.objectives.idol import _term_options
from tests.objectives.common import LossContract, assert_outputs_close, make_batch

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "loss" / "idol.yaml"

PRETRAIN_PREDICTED = (
    ("plan", "offset"),
    ("plan", "offset_imitation_logit"),
    ("plan", "imitation_logit"),
    *(("plan", "metric_logit", m) for m in METRICS_V1),
    ("plan", "bev_logits"),
    ("plan", "bev_future_logits"),
)


class TestIDOLLoss(LossContract):
    """The default objective (imitation pretraining on the metric cache)."""

    loss_cls = IDOLLoss
    default_keys = {f.name: f.default for f in dataclasses.fields(IDOLLoss._AcceptedKeys)}
    predicted = PRETRAIN_PREDICTED
    lr = 0.02


class TestIDOLLossFineTuning(LossContract):
    """Reward fine-tuning: online labels of the planner's candidates, best-score winner, policy term on."""

    loss_cls = IDOLLoss
    loss_kwargs = {
        "weights": {"policy": 1.0},
        "off": {"winner": "best_score"},
        "sim": {"candidates": "candidate"},
    }
    default_keys = TestIDOLLoss.default_keys
    predicted = (*PRETRAIN_PREDICTED, ("plan", "score"))
    lr = 0.02

    def make_batch(self, seed: int = 0):
        batch = make_batch(seed)
        batch["candidates", "trajectory"] = batch["plan", "trajectory"].clone()
        return batch


class TestIDOLLossRewardFineTuning(TestIDOLLossFineTuning):
    """Every reward fine-tuning term on: group-relative offsets and selection, the reference."""

    loss_kwargs = {**TestIDOLLossFineTuning.loss_kwargs,
                   "weights": {"policy": 1.0, "group_offset": 1.0, "group_selection": 1.0, "ref": 0.5}}
    predicted = (*TestIDOLLossFineTuning.predicted, ("plan", "selection_logit"))


def test_accepted_keys_are_the_union_of_the_terms():
    union = {}
    for cls in TERMS.values():
        for f in dataclasses.fields(cls._AcceptedKeys):
            assert union.setdefault(f.name, f.default) == f.default, f"{f.name} has two defaults"
    assert TestIDOLLoss.default_keys == union


def test_loss_entries_are_the_weighted_terms_and_sum_to_the_total():
    batch = make_batch()
    weights = {"off": 2.0, "off_im": 0.3, "im": 0.7, "sim": 1.5, "map": 0.25, "policy": 0.4, "group_offset": 0.6,
               "group_selection": 0.8, "ref": 0.9}
    loss = IDOLLoss(weights=weights)
    out = loss(batch)
    expected_total = 0.0
    for name, cls in TERMS.items():
        options = {"candidates": "anchor"} if name == "sim" else {}
        term = cls(**options)(batch)
        for key in term.keys():
            if key.startswith("loss_"):
                torch.testing.assert_close(out[key], weights[name] * term[key])
                torch.testing.assert_close(out["unweighted_" + key.removeprefix("loss_")], term[key])
                expected_total = expected_total + weights[name] * term[key]
            else:
                torch.testing.assert_close(out[key], term[key])
    torch.testing.assert_close(total_loss(out), expected_total)
    assert sorted(k for k in out.keys() if k.startswith("loss_")) == sorted(
        ["loss_off", "loss_off_im", "loss_im", "loss_sim", "loss_map", "loss_map_future", "loss_policy",
         "loss_group_offset", "loss_group_selection", "loss_ref_kl", "loss_ref_bc"]
    )


def test_zero_weight_removes_the_term_and_its_gradient():
    batch = make_batch()
    logits = batch["plan", "imitation_logit"].clone().requires_grad_(True)
    batch["plan", "imitation_logit"] = logits
    offsets = batch["plan", "offset"].clone().requires_grad_(True)
    batch["plan", "offset"] = offsets
    loss = IDOLLoss(weights={"im": 0.0})
    assert ("plan", "imitation_logit") not in loss.in_keys
    out = loss(batch)
    assert "loss_im" not in out.keys() and "unweighted_im" not in out.keys() and "im_accuracy" not in out.keys()
    total_loss(out).backward()
    assert logits.grad is None and offsets.grad is not None
    # a model without a BEV decoder trains with weights.map = 0
    no_bev = make_batch().exclude(("plan", "bev_logits"), ("plan", "bev_future_logits"), "target")
    assert "loss_map" not in IDOLLoss(weights={"map": 0.0})(no_bev).keys()


def test_weights_are_fixed_at_construction():
    loss = IDOLLoss()
    with pytest.raises(TypeError):
        loss.weights["policy"] = 1.0  # would silently desynchronise in_keys / out_keys


def test_fine_tuning_terms_are_off_by_default():
    loss = IDOLLoss()
    for name in ("policy", "group_offset", "group_selection", "ref"):
        assert DEFAULT_WEIGHTS[name] == 0.0 and name not in loss.enabled_terms
    assert ("plan", "score") not in loss.in_keys and not any(key[0] in ("samples", "reference") for key in loss.in_keys)
    assert "loss_policy" in IDOLLoss(weights={"policy": 1.0})(make_batch()).keys()


def test_set_keys_remaps_in_every_term():
    loss = IDOLLoss()
    loss.set_keys(anchor=("vocab", "anchor"), label_valid=("labels", "valid"))
    for name in ("off", "off_im", "im", "sim"):
        assert loss.terms[name].tensor_keys.anchor == ("vocab", "anchor")
    for name in ("off", "sim", "policy"):
        assert loss.terms[name].tensor_keys.label_valid == ("labels", "valid")
    assert ("vocab", "anchor") in loss.in_keys and ("plan", "anchor") not in loss.in_keys


# --- configuration -----------------------------------------------------------------------
def test_default_config_is_the_code_default():
    from_yaml = IDOLLoss.from_config(OmegaConf.load(CONFIG))
    code = IDOLLoss()
    assert from_yaml.weights == code.weights and from_yaml.reduction == code.reduction
    for name in TERMS:
        for option in _term_options(name):
            assert getattr(from_yaml.terms[name], option) == getattr(code.terms[name], option), f"{name}.{option}"
    batch = make_batch()
    assert_outputs_close(from_yaml(batch), code(batch))


def test_config_holds_every_option_of_every_term():
    config = OmegaConf.to_container(OmegaConf.load(CONFIG))
    assert set(config) == {"reduction", "weights", *TERMS}
    assert set(config["weights"]) == set(TERMS)
    for name in TERMS:
        assert set(config[name]) == set(_term_options(name)), name


def _leaves(tree, prefix=()):
    for key, value in tree.items():
        if isinstance(value, dict):
            yield from _leaves(value, (*prefix, key))
        else:
            yield (*prefix, key)


#: One other valid value per key of configs/loss/idol.yaml.
ALTERNATIVES = {
    ("reduction",): "sum",
    ("weights", "off"): 0.5,
    ("weights", "off_im"): 0.5,
    ("weights", "im"): 0.5,
    ("weights", "sim"): 0.5,
    ("weights", "map"): 0.5,
    ("weights", "policy"): 0.0,
    ("off", "winner"): "best_score",
    ("off_im", "tau"): 0.5,
    ("off_im", "squared"): True,
    ("off_im", "candidates"): "candidate",
    ("im", "tau"): 0.5,
    ("im", "squared"): True,
    ("im", "candidates"): "candidate",
    ("sim", "candidates"): "candidate",
    ("sim", "metrics"): "v2",
    ("sim", "metric_weights"): {"nc": 3.0, "dac": 3.0},
    ("sim", "match_atol"): 1e-5,
    ("map", "focal_gamma"): 2.0,
    ("map", "current_weight"): 1.0,
    ("map", "future_weight"): 1.0,
    ("map", "ignore_index"): 0,
    ("policy", "temperature"): 0.5,
    ("policy", "eps"): 0.5,
    ("weights", "group_offset"): 0.0,
    ("weights", "group_selection"): 0.0,
    ("weights", "ref"): 0.0,
    ("group_offset", "sigma"): [0.3, 0.3, 0.03],
    ("group_offset", "degree"): 3,
    ("group_offset", "baseline"): "candidate",
    ("group_offset", "positive_only"): True,
    ("group_offset", "clip_epsilon"): 0.2,
    ("group_offset", "safety_rule"): True,
    ("group_offset", "eps"): 0.5,
    ("group_selection", "reward"): "sample_max",
    ("group_selection", "temperature"): 0.5,
    ("group_selection", "eps"): 0.5,
    ("ref", "kl_coef"): 0.5,
    ("ref", "bc_coef"): 0.5,
    ("ref", "temperature"): 0.5,
    ("ref", "norm"): "l2",
}


#: Keys whose alternative makes this batch's labels unacceptable (the labelled trajectories
#: are the anchors + 1e-4): they change what the loss accepts rather than its value.
REJECTING = {("sim", "candidates"), ("sim", "match_atol")}


def _outcome(config, batch):
    try:
        return IDOLLoss.from_config(config)(batch)
    except ValueError as err:
        return err


def test_every_config_key_is_read():
    config = OmegaConf.to_container(OmegaConf.load(CONFIG))
    assert set(_leaves(config)) == set(ALTERNATIVES), "each key of the config needs an entry here"
    for name in ("policy", "group_offset", "group_selection", "ref"):
        config["weights"][name] = 1.0  # every term on, so that each term's options show
    batch = make_batch()
    batch["candidates", "trajectory"] = batch["candidates", "trajectory"] + 1e-4  # within 1e-3, not 1e-5
    base = _outcome(config, batch)
    assert not isinstance(base, Exception), base
    for path, value in ALTERNATIVES.items():
        changed = OmegaConf.create(config)
        OmegaConf.update(changed, ".".join(path), value, merge=False)
        assert OmegaConf.select(changed, ".".join(path)) != OmegaConf.select(OmegaConf.create(config), ".".join(path))
        other = _outcome(changed, batch)
        if path in REJECTING:
            assert isinstance(other, ValueError), f"changing {'.'.join(path)} changed nothing"
            continue
        assert not isinstance(other, Exception), (path, other)
        differs = set(other.keys()) != set(base.keys()) or any(
            not torch.allclose(other[k].float(), base[k].float()) for k in base.keys()
        )
        assert differs, f"changing {'.'.join(path)} changed nothing"


def test_config_is_a_hydra_group():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIG.parents[1]), version_base="1.3"):
        cfg = compose(overrides=["+loss=idol", "loss.weights.policy=1.0", "loss.off.winner=best_score"])
    loss = IDOLLoss.from_config(cfg.loss)
    assert loss.weights["policy"] == 1.0 and loss.terms["off"].winner == "best_score"


def test_config_errors_name_the_key():
    with pytest.raises(ValueError, match="unknown key.*'weight'"):
        IDOLLoss.from_config({"weight": {"off": 1.0}})
    with pytest.raises(ValueError, match=r"loss\.weights.*'offset'"):
        IDOLLoss.from_config({"weights": {"offset": 1.0}})
    with pytest.raises(ValueError, match=r"loss\.weights\.map must be >= 0"):
        IDOLLoss.from_config({"weights": {"map": -1.0}})
    with pytest.raises(ValueError, match=r"loss\.sim.*'gamma'"):
        IDOLLoss.from_config({"sim": {"gamma": 2.0}})
    with pytest.raises(ValueError, match=r"loss\.off.*winner"):
        IDOLLoss.from_config({"off": {"winner": "closest"}})
    with pytest.raises(ValueError, match=r"loss\.map.*'reduction'"):
        IDOLLoss.from_config({"map": {"reduction": "sum"}})  # one reduction for the whole objective
    with pytest.raises(ValueError, match="quote the key"):
        IDOLLoss.from_config(OmegaConf.create("weights:\n  off: 1.0\n"))  # YAML 1.1: off is false
    with pytest.raises(TypeError, match="loss.im"):
        IDOLLoss.from_config({"im": [1.0]})
