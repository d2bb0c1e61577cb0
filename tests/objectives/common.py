"""Shared fixtures and the contract every loss test inherits (TorchRL's test/objectives style).

:func:`make_batch` builds one TensorDict holding every entry any loss reads (planner
predictions, expert, candidate labels, BEV targets), small enough to keep each test fast.
:class:`LossContract` is the base class: a loss test declares the loss class, its options,
its default keys and the entries it predicts, and inherits the checks every loss must pass.
"""

from __future__ import annotations

import dataclasses
import doctest
import inspect
import re

import pytest
import torch
from tensordict import TensorDict
from tensordict.utils import NestedKey
from torch import nn

from idol_rl.data.keys import ALL_METRICS, NUM_BEV_CLASSES, PLAN_STEPS
from idol_rl.objectives import REDUCTIONS, total_loss
from idol_rl.objectives.common import key_name

B, K, U, H, W = 3, 6, 2, 4, 5
G = 4  # exploration samples per candidate


def make_anchors(k: int = K, generator: torch.Generator | None = None) -> torch.Tensor:
    """``[k, 8, 3]`` plausible plans: forward speeds 0..12 m/s, gentle curvature."""
    t = torch.arange(1, PLAN_STEPS + 1, dtype=torch.float32) * 0.5  # [8] s
    speed = torch.rand(k, 1, generator=generator) * 12.0
    yaw_rate = (torch.rand(k, 1, generator=generator) - 0.5) * 0.4
    heading = yaw_rate * t  # [k, 8] rad
    x = speed * t
    y = 0.5 * speed * yaw_rate * t.square()
    return torch.stack([x, y, heading], -1)  # [k, 8, 3]


def make_batch(seed: int = 0, *, b: int = B, k: int = K, u: int = U, h: int = H, w: int = W) -> TensorDict:
    """A batch of ``b`` scenes with ``k`` candidates, every key of the objective present.

    Candidate labels are those of the anchors (the metric cache), so ``SimRewardLoss`` in
    ``candidates="anchor"`` mode accepts them; one candidate per scene has no label. The
    reward fine-tuning entries follow (drawn after the others, which they leave unchanged):
    ``G`` scored exploration samples around every candidate (``samples``), the selection
    logit and a pretrained planner's outputs (``reference``).
    """
    g = torch.Generator().manual_seed(seed)
    anchor = make_anchors(k, g)  # [K, 8, 3]
    offset = 0.3 * torch.randn(b, k, PLAN_STEPS, 3, generator=g)  # [B, K, 8, 3]
    nearest = torch.randint(0, k, (b,), generator=g)
    expert = anchor[nearest] + 0.2 * torch.randn(b, PLAN_STEPS, 3, generator=g)  # [B, 8, 3]
    valid = torch.ones(b, k, dtype=torch.bool)
    valid[torch.arange(b), torch.randint(0, k, (b,), generator=g)] = False
    labels = {m: torch.rand(b, k, generator=g) for m in ALL_METRICS}
    labels["nc"] = torch.randint(0, 3, (b, k), generator=g).float() / 2  # NC in {0, 0.5, 1}
    batch = TensorDict(
        {
            "plan": {
                "anchor": anchor,
                "offset": offset,
                "trajectory": anchor + offset,
                "imitation_logit": torch.randn(b, k, generator=g),
                "offset_imitation_logit": torch.randn(b, k, generator=g),
                "score": torch.randn(b, k, generator=g),
                "metric_logit": {m: torch.randn(b, k, generator=g) for m in ALL_METRICS},
                "bev_logits": torch.randn(b, NUM_BEV_CLASSES, h, w, generator=g),
                "bev_future_logits": torch.randn(b, u, NUM_BEV_CLASSES, h, w, generator=g),
            },
            "expert": {"trajectory": expert},
            "candidates": {
                "trajectory": anchor.expand(b, k, PLAN_STEPS, 3).clone(),
                "label_valid": valid,
                "score": torch.rand(b, k, generator=g),
                **labels,
            },
            "target": {
                "bev_semantic": torch.randint(0, NUM_BEV_CLASSES, (b, h, w), generator=g),
                "bev_semantic_future": torch.randint(0, NUM_BEV_CLASSES, (b, u, h, w), generator=g),
            },
        },
        batch_size=[],
    )
    from idol_rl.modules.exploration import TrajectoryGaussian

    noise = TrajectoryGaussian([0.5, 0.5, 0.05], degree=2)  # GroupRelativeOffsetLoss's default
    mean = anchor + offset  # [B, K, 8, 3]
    drawn = noise.sample(mean, G, generator=g)  # [B, K, G, 8, 3]
    sample_labels = {m: torch.rand(b, k, G, generator=g) for m in ALL_METRICS}
    sample_labels["nc"] = torch.randint(0, 3, (b, k, G), generator=g).float() / 2
    sample_labels["dac"] = torch.randint(0, 2, (b, k, G), generator=g).float()
    batch["samples"] = {"trajectory": drawn, "candidate": torch.arange(k).expand(b, k).clone(),
                        "log_prob": noise.log_prob(drawn, mean[:, :, None]), "score": torch.rand(b, k, G, generator=g),
                        **sample_labels}
    batch["plan", "selection_logit"] = 0.1 * torch.randn(b, k, generator=g)
    batch["reference"] = {"offset": offset + 0.1 * torch.randn(b, k, PLAN_STEPS, 3, generator=g),
                          "score": torch.randn(b, k, generator=g)}
    return batch


def as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def loss_entries(out: TensorDict) -> list[str]:
    return sorted(k for k in out.keys() if k.startswith("loss_"))


def assert_outputs_close(a: TensorDict, b: TensorDict, **tol) -> None:
    assert set(a.keys()) == set(b.keys())
    for key in a.keys():
        torch.testing.assert_close(a[key], b[key], **tol, msg=lambda m, key=key: f"{key}: {m}")


class LossContract:
    """The checks every loss passes. Subclasses (named ``Test*``) set the class attributes.

    Attributes:
        loss_cls: the loss class.
        loss_kwargs: options for the loss under test.
        default_keys: ``_AcceptedKeys`` field -> default key, as the documentation states.
        predicted: the entries the loss must send gradient to (all other float entries get none).
        lr, steps: the fixed-batch optimisation of :meth:`test_loss_decreases`.
    """

    loss_cls: type
    loss_kwargs: dict = {}
    default_keys: dict[str, NestedKey] = {}
    predicted: tuple[NestedKey, ...] = ()
    lr: float = 0.05
    steps: int = 15

    def make_loss(self, **kwargs):
        return self.loss_cls(**{**self.loss_kwargs, **kwargs})

    def make_batch(self, seed: int = 0) -> TensorDict:
        return make_batch(seed)

    def derive(self, step: TensorDict, batch: TensorDict) -> None:
        """Recompute, in ``step``, the entries a model derives from the predicted ones (none by
        default): e.g. the planner's score holds its selection logit."""

    # --- keys ---------------------------------------------------------------------------
    def test_default_keys(self):
        loss = self.make_loss()
        names = {f.name for f in dataclasses.fields(loss.tensor_keys)}
        assert names == set(self.default_keys)
        for name, key in self.default_keys.items():
            assert getattr(loss.tensor_keys, name) == key, name

    def test_unknown_key_raises(self):
        with pytest.raises(ValueError, match="not_a_key"):
            self.make_loss().set_keys(not_a_key=("plan", "x"))

    def test_set_keys_remaps(self):
        batch = self.make_batch()
        reference = self.make_loss()(batch)
        loss = self.make_loss()
        remap = {f.name: ("moved", *as_tuple(getattr(loss.tensor_keys, f.name))) for f in dataclasses.fields(loss.tensor_keys)}
        loss.set_keys(**remap)
        assert all(as_tuple(key)[0] == "moved" for key in loss.in_keys)
        # Nothing is left at the default keys: an entry read from there would raise.
        moved = TensorDict({"moved": batch}, batch_size=[])
        assert_outputs_close(loss(moved), reference)
        loss.set_keys(**dict.fromkeys(remap))  # None restores the defaults
        assert_outputs_close(loss(batch), reference)

    # --- input is read only -----------------------------------------------------------
    def test_input_not_mutated(self):
        batch = self.make_batch()
        before = batch.clone()
        tensors = {key: batch.get(key) for key in batch.keys(True, True)}
        self.make_loss()(batch)
        assert set(batch.keys(True, True)) == set(tensors)
        for key, value in tensors.items():
            assert batch.get(key) is value, f"{key} was replaced"
            assert torch.equal(value, before.get(key)), f"{key} was written to"

    # --- output and reduction ---------------------------------------------------------
    def test_out_keys(self):
        loss = self.make_loss()
        batch = self.make_batch()
        for key in self.predicted:
            batch.set(key, batch.get(key).clone().requires_grad_(True))
        out = loss(batch)
        assert set(out.keys()) == set(loss.out_keys)
        assert loss_entries(out), "a loss writes at least one loss_* entry"
        for key in loss_entries(out):
            assert out[key].shape == () and torch.isfinite(out[key]), key
            assert out[key].requires_grad, f"{key} is detached"
        for key in set(out.keys()) - set(loss_entries(out)):
            assert not out[key].requires_grad, f"diagnostic {key} carries a graph"

    def test_reductions(self):
        batch = self.make_batch()
        outs = {r: self.make_loss(reduction=r)(batch) for r in REDUCTIONS}
        for key in loss_entries(outs["none"]):
            per_scene = outs["none"][key]
            assert per_scene.shape == (B,), key
            torch.testing.assert_close(outs["sum"][key], per_scene.sum())
            torch.testing.assert_close(outs["mean"][key], per_scene.mean())  # every scene contributes here
        assert loss_entries(outs["none"]) == loss_entries(outs["mean"])

    def test_reduction_is_keyword_only_and_checked(self):
        params = list(inspect.signature(self.loss_cls.__init__).parameters.values())[1:]
        assert "reduction" in [p.name for p in params]
        assert all(p.kind is inspect.Parameter.KEYWORD_ONLY for p in params)
        with pytest.raises(ValueError, match="reduction"):
            self.make_loss(reduction="average")

    # --- gradients ----------------------------------------------------------------------
    def test_gradient_reaches_predictions_only(self):
        batch = self.make_batch()
        floats = [key for key in batch.keys(True, True) if batch.get(key).is_floating_point()]
        for key in floats:
            batch.set(key, batch.get(key).detach().clone().requires_grad_(True))
        total_loss(self.make_loss()(batch)).backward()
        for key in floats:
            grad = batch.get(key).grad
            if key in self.predicted:
                assert grad is not None and grad.abs().sum() > 0, f"no gradient reaches {key}"
            else:
                assert grad is None, f"gradient leaks into {key}"

    def test_loss_decreases(self):
        batch = self.make_batch()
        loss = self.make_loss()
        params = {key: nn.Parameter(batch.get(key).detach().clone()) for key in self.predicted}
        optimiser = torch.optim.Adam(params.values(), lr=self.lr)
        values = []
        for _ in range(self.steps):
            step = batch.copy()
            for key, p in params.items():
                step.set(key, p)
            self.derive(step, batch)
            value = total_loss(loss(step))
            values.append(value.item())
            optimiser.zero_grad()
            value.backward()
            optimiser.step()
        assert values[-1] < values[0] - 1e-3 * max(1.0, abs(values[0])), values

    # --- bad input ----------------------------------------------------------------------
    def test_missing_key_raises(self):
        batch = self.make_batch()
        loss = self.make_loss()
        for key in loss.in_keys:
            with pytest.raises(KeyError, match=re.escape(key_name(key))):
                loss(batch.exclude(key))

    def test_wrong_shape_raises(self):
        batch = self.make_batch()
        loss = self.make_loss()
        for key in loss.in_keys:
            value = batch.get(key)
            bad = batch.clone()
            bad.set(key, value.unsqueeze(-1).expand(*value.shape, 2).clone())
            with pytest.raises(ValueError, match=re.escape(key_name(key)) + ".*expected shape"):
                loss(bad)

    def test_batch_sized_tensordict(self):
        """A replay-buffer sample has batch size [B] and per-scene anchors: same result."""
        batch = self.make_batch()
        sample = batch.clone()
        sample["plan", "anchor"] = batch["plan", "anchor"].expand(B, -1, -1, -1).clone()
        sample.batch_size = [B]
        assert_outputs_close(self.make_loss()(sample), self.make_loss()(batch))

    # --- determinism, tensor calls, documentation ---------------------------------------
    def test_deterministic(self):
        assert_outputs_close(self.make_loss()(self.make_batch()), self.make_loss()(self.make_batch()), rtol=0, atol=0)

    def test_call_with_tensors(self):
        batch = self.make_batch()
        loss = self.make_loss()
        expected = loss(batch)
        kwargs = {"_".join(as_tuple(key)): batch.get(key) for key in loss.in_keys}
        result = loss(**kwargs)
        result = result if isinstance(result, tuple) else (result,)
        assert len(result) == len(loss.out_keys)
        for key, value in zip(loss.out_keys, result, strict=True):
            torch.testing.assert_close(value, expected[key])

    def test_select_out_keys(self):
        batch = self.make_batch()
        loss = self.make_loss()
        first = loss_entries(loss(batch))[0]
        expected = loss(batch)[first]
        loss.select_out_keys(first)
        assert list(loss(batch).keys()) == [first]
        kwargs = {"_".join(as_tuple(key)): batch.get(key) for key in loss.in_keys}
        torch.testing.assert_close(loss(**kwargs), expected)

    def test_docstring_example_runs(self):
        tests = [t for t in doctest.DocTestFinder().find(self.loss_cls, globs={}) if t.examples]
        assert tests, "the docstring has a runnable example"
        runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS)
        for test in tests:
            runner.run(test)
        assert runner.summarize(verbose=False).failed == 0
