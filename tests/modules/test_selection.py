"""The selection head: zero at the start (selection unchanged), older checkpoints load, only it learns from its logit."""

from __future__ import annotations

import pytest
import torch

from tests.modules.helpers import build, make_obs


def _plan(planner, obs):
    planner.eval()
    with torch.no_grad():
        return planner(obs.clone())


def test_untrained_head_leaves_the_score_and_selection_unchanged():
    with_head, without = build(), build(overrides=["reward.score.selection=0"])
    assert without.selection is None and ("plan", "selection_logit") not in without.out_keys
    shared = {k: v for k, v in with_head.state_dict().items() if not k.startswith("selection.")}
    without.load_state_dict(shared, strict=True)  # the same network but the head: built last, same initial weights
    obs = make_obs(with_head.config, 3)
    a, b = _plan(with_head, obs), _plan(without, obs)
    assert (a["plan", "selection_logit"] == 0).all()
    assert torch.equal(a["plan", "score"], b["plan", "score"]) and torch.equal(a["plan", "selected"], b["plan", "selected"])


def test_a_checkpoint_without_the_head_loads_with_a_zero_head_and_says_so():
    old = {k: v for k, v in build(seed=1).state_dict().items() if not k.startswith("selection.")}
    planner = build(seed=2)
    with pytest.warns(UserWarning, match="no selection head"):
        planner.load_state_dict(old, strict=True)
    assert (_plan(planner, make_obs(planner.config, 2))["plan", "selection_logit"] == 0).all()
    partial = {**old, "selection.anchor_bias": torch.zeros(16)}  # a broken head is still an error
    with pytest.raises(RuntimeError, match="selection.net"):
        build().load_state_dict(partial, strict=True)


def test_an_untrained_head_of_another_layout_is_replaced_a_trained_one_is_refused():
    other = {k: v for k, v in build(seed=1).state_dict().items() if not k.startswith("selection.")}
    untrained = {**other, "selection.net.0.weight": torch.randn(32, 38), "selection.net.0.bias": torch.randn(32),
                 "selection.net.2.weight": torch.zeros(1, 32), "selection.net.2.bias": torch.zeros(1),
                 "selection.anchor_bias": torch.zeros(16)}  # the first layout: no path features
    planner = build(seed=2)
    with pytest.warns(UserWarning, match="untrained selection head of another layout"):
        planner.load_state_dict(untrained, strict=True)
    trained = {**untrained, "selection.anchor_bias": torch.ones(16)}
    with pytest.raises(RuntimeError, match="selection"):
        build().load_state_dict(trained, strict=True)


def test_logit_moves_the_selection_and_trains_the_head_alone():
    planner = build()
    obs = make_obs(planner.config, 2)
    planner.train()
    out = planner(obs.clone())
    out["plan", "selection_logit"].sum().backward()
    grads = {n for n, p in planner.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert grads and all(n.startswith("selection.") for n in grads)
    with torch.no_grad():
        planner.selection.anchor_bias[5] = 100.0
    assert (_plan(planner, obs)["plan", "score"].argmax(-1) == 5).all()


def test_a_zero_head_nothing_trains_is_skipped_with_the_same_output(monkeypatch):
    """Untrained and out of reach of any gradient (no_grad, or frozen as pretraining freezes it):
    the planner skips the head (its path tracking is the cost) and writes the zero logit it
    would have given; a head that learns, or has learnt, is run."""
    planner = build()
    obs = make_obs(planner.config, 2)
    computed = _plan(planner, obs)
    calls = []
    original = type(planner.selection).logit
    monkeypatch.setattr(type(planner.selection), "logit", lambda self, *a: calls.append(1) or original(self, *a))
    skipped = _plan(planner, obs)
    assert not calls and torch.equal(skipped["plan", "selection_logit"], computed["plan", "selection_logit"])
    assert torch.equal(skipped["plan", "score"], computed["plan", "score"])
    planner.train()
    planner(obs.clone())  # gradients on, the head's parameters require them: it runs
    assert len(calls) == 1
    planner.selection.requires_grad_(False)
    planner(obs.clone())  # frozen and untrained: skipped
    assert len(calls) == 1
    with torch.no_grad():
        planner.selection.anchor_bias[3] = 0.5  # trained: it runs even without gradients
    _plan(planner, obs)
    assert len(calls) == 2
