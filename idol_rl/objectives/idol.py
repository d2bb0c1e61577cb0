"""The combined IDOL objective: the per-term losses with their weights, built from config."""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import dataclass, fields
from types import MappingProxyType

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn

from idol_rl.objectives.bev_semantic import BEVSemanticLoss
from idol_rl.objectives.common import IDOLLossModule, Reduction, as_plain_dict
from idol_rl.objectives.group_relative_offset import GroupRelativeOffsetLoss
from idol_rl.objectives.group_relative_selection import GroupRelativeSelectionLoss
from idol_rl.objectives.imitation import ImitationRewardLoss, OffsetImitationLoss
from idol_rl.objectives.offset_wta import OffsetWTALoss
from idol_rl.objectives.reference import ReferenceLoss
from idol_rl.objectives.selection_policy import SelectionPolicyLoss
from idol_rl.objectives.sim_reward import SimRewardLoss

#: The terms of the objective: config name -> loss class, in the order of the spec.
TERMS: dict[str, type[IDOLLossModule]] = {
    "off": OffsetWTALoss,
    "off_im": OffsetImitationLoss,
    "im": ImitationRewardLoss,
    "sim": SimRewardLoss,
    "map": BEVSemanticLoss,
    "policy": SelectionPolicyLoss,
    "group_offset": GroupRelativeOffsetLoss,
    "group_selection": GroupRelativeSelectionLoss,
    "ref": ReferenceLoss,
}

#: Default weights: WoTE's (off 1, off-im 0.1, im 1, sim 1, map 1); the reward fine-tuning
#: terms (policy, group_offset, group_selection, ref) are off.
DEFAULT_WEIGHTS: dict[str, float] = {"off": 1.0, "off_im": 0.1, "im": 1.0, "sim": 1.0, "map": 1.0, "policy": 0.0,
                                     "group_offset": 0.0, "group_selection": 0.0, "ref": 0.0}

#: Options that differ from the term classes' own defaults (SimRewardLoss has no default
#: for ``candidates``: the objective's default is imitation pretraining on the metric cache).
DEFAULT_OPTIONS: dict[str, dict[str, object]] = {"sim": {"candidates": "anchor"}}

_CONFIG_KEYS = ("reduction", "weights", *TERMS)


def _term_options(name: str) -> tuple[str, ...]:
    params = inspect.signature(TERMS[name].__init__).parameters
    return tuple(p for p in params if p not in ("self", "reduction"))


class IDOLLoss(IDOLLossModule):
    """The IDOL training objective (MODEL_AND_LOSSES.md, "Objective").

    ``L = w_off L_off + w_off_im L_off-im + w_im L_im + w_sim L_sim + w_map L_map
    (+ w_policy L_policy + w_group_offset L_group_offset + w_group_selection L_group_selection
    + w_ref L_ref)``: it owns one loss module per term (:data:`TERMS`) and returns
    each *weighted* term as its ``loss_*`` entry, so that, as everywhere in TorchRL, the
    total to back-propagate is the sum of the ``loss_*`` entries
    (:func:`idol_rl.objectives.total_loss`). The unweighted value of each ``loss_x`` entry
    is reported as ``unweighted_x`` (detached), and every term's diagnostics pass through
    under their own names. A term of weight 0 is not computed: its entries are absent and
    its input keys are not read (so a model without, e.g., BEV decoding can train with
    ``weights.map = 0``). The reward fine-tuning terms (selection policy, group-relative
    offsets and selection, reference) have weight 0 by default.

    Keyword Args:
        weights (mapping): weight per term name (``off``, ``off_im``, ``im``, ``sim``,
            ``map``, ``policy``, ``group_offset``, ``group_selection``, ``ref``), >= 0; missing
            names take :data:`DEFAULT_WEIGHTS`.
        reduction (str): ``"mean"`` (default), ``"sum"`` or ``"none"``, for every term.
        off, off_im, im, sim, map, policy, group_offset, group_selection, ref (mapping,
            optional): keyword options of each term's loss class (:class:`OffsetWTALoss`,
            :class:`OffsetImitationLoss`, :class:`ImitationRewardLoss`, :class:`SimRewardLoss`,
            :class:`BEVSemanticLoss`, :class:`SelectionPolicyLoss`,
            :class:`GroupRelativeOffsetLoss`, :class:`GroupRelativeSelectionLoss`,
            :class:`ReferenceLoss`); an unknown option is an error.

    :meth:`from_config` builds it from a plain dict or an OmegaConf config with exactly
    these keys (``configs/loss/idol.yaml`` is the default). :meth:`set_keys` accepts every
    key of every term and remaps it in each term that reads it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from idol_rl.objectives import IDOLLoss, total_loss
        >>> B, K = 2, 8
        >>> anchor = torch.randn(K, 8, 3)
        >>> metrics = ("nc", "dac", "ep", "ttc", "comfort")
        >>> data = TensorDict({
        ...     "plan": {"anchor": anchor, "offset": torch.randn(B, K, 8, 3),
        ...              "imitation_logit": torch.randn(B, K), "offset_imitation_logit": torch.randn(B, K),
        ...              "metric_logit": {m: torch.randn(B, K) for m in metrics}},
        ...     "expert": {"trajectory": torch.randn(B, 8, 3)},
        ...     "candidates": {"trajectory": anchor.expand(B, K, 8, 3), "label_valid": torch.ones(B, K, dtype=torch.bool),
        ...                    **{m: torch.rand(B, K) for m in metrics}},
        ... }, batch_size=[])
        >>> loss = IDOLLoss.from_config({"weights": {"map": 0.0}})  # no BEV decoder here
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_im', 'loss_off', 'loss_off_im', 'loss_sim']
        >>> torch.allclose(out["loss_off_im"], 0.1 * out["unweighted_off_im"])
        True
        >>> total = total_loss(out)  # what a trainer back-propagates
    """

    @dataclass
    class _AcceptedKeys:
        """Every key of every term (see each term's ``_AcceptedKeys`` for shapes)."""

        offset: NestedKey = ("plan", "offset")
        anchor: NestedKey = ("plan", "anchor")
        trajectory: NestedKey = ("plan", "trajectory")
        expert_trajectory: NestedKey = ("expert", "trajectory")
        imitation_logit: NestedKey = ("plan", "imitation_logit")
        offset_imitation_logit: NestedKey = ("plan", "offset_imitation_logit")
        metric_logit: NestedKey = ("plan", "metric_logit")
        metric_label: NestedKey = "candidates"
        label_valid: NestedKey = ("candidates", "label_valid")
        candidate_score: NestedKey = ("candidates", "score")
        candidate_trajectory: NestedKey = ("candidates", "trajectory")
        score: NestedKey = ("plan", "score")
        bev_logits: NestedKey = ("plan", "bev_logits")
        bev_target: NestedKey = ("target", "bev_semantic")
        bev_future_logits: NestedKey = ("plan", "bev_future_logits")
        bev_future_target: NestedKey = ("target", "bev_semantic_future")
        sample_trajectory: NestedKey = ("samples", "trajectory")
        sample_candidate: NestedKey = ("samples", "candidate")
        sample_score: NestedKey = ("samples", "score")
        sample_log_prob: NestedKey = ("samples", "log_prob")
        sample_label: NestedKey = "samples"
        selection_logit: NestedKey = ("plan", "selection_logit")
        reference_score: NestedKey = ("reference", "score")
        reference_offset: NestedKey = ("reference", "offset")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        *,
        weights: Mapping[str, float] | None = None,
        reduction: Reduction | None = None,
        off: Mapping | None = None,
        off_im: Mapping | None = None,
        im: Mapping | None = None,
        sim: Mapping | None = None,
        map: Mapping | None = None,  # noqa: A002 - the config section's name
        policy: Mapping | None = None,
        group_offset: Mapping | None = None,
        group_selection: Mapping | None = None,
        ref: Mapping | None = None,
    ) -> None:
        super().__init__(reduction=reduction)
        given = as_plain_dict(weights, "loss.weights")
        unknown = sorted(set(given) - set(TERMS))
        if unknown:
            raise ValueError(f"loss.weights: unknown term(s) {unknown}; the terms are {list(TERMS)}")
        resolved: dict[str, float] = {}
        for name in TERMS:
            value = float(given.get(name, DEFAULT_WEIGHTS[name]))
            if not value >= 0:
                raise ValueError(f"loss.weights.{name} must be >= 0, got {value!r}")
            resolved[name] = value
        # Read-only: which terms run (and so in_keys / out_keys) is fixed at construction.
        self.weights: Mapping[str, float] = MappingProxyType(resolved)
        sections = {"off": off, "off_im": off_im, "im": im, "sim": sim, "map": map, "policy": policy,
                    "group_offset": group_offset, "group_selection": group_selection, "ref": ref}
        self.terms = nn.ModuleDict({name: self._build_term(name, sections[name]) for name in TERMS})
        out_keys: list[str] = []
        for name in self.enabled_terms:
            for key in self.terms[name].out_keys:
                out_keys += [key, "unweighted_" + key.removeprefix("loss_")] if key.startswith("loss_") else [key]
        if len(set(out_keys)) != len(out_keys):  # pragma: no cover - guards future terms
            raise RuntimeError(f"two terms write the same output entry: {out_keys}")
        self.out_keys = out_keys

    def _build_term(self, name: str, options: Mapping | None) -> IDOLLossModule:
        opts = {**DEFAULT_OPTIONS.get(name, {}), **as_plain_dict(options, f"loss.{name}")}
        allowed = _term_options(name)
        unknown = sorted(set(opts) - set(allowed))
        if unknown:
            raise ValueError(f"loss.{name}: unknown option(s) {unknown}; {TERMS[name].__name__} accepts {list(allowed)}")
        try:
            return TERMS[name](**opts, reduction=self.reduction)
        except (TypeError, ValueError) as err:
            raise ValueError(f"loss.{name}: {err}") from err

    @classmethod
    def from_config(cls, config: Mapping | None = None) -> IDOLLoss:
        """Build from a plain dict or an OmegaConf ``DictConfig`` (the hydra ``loss`` group).

        Keys: ``reduction``, ``weights`` and one section per term (:data:`TERMS`); every key
        is optional (defaults as :class:`IDOLLoss`) and an unknown key is an error.
        """
        config = as_plain_dict(config, "loss")
        unknown = sorted(set(config) - set(_CONFIG_KEYS))
        if unknown:
            raise ValueError(f"loss: unknown key(s) {unknown}; the keys are {list(_CONFIG_KEYS)}")
        return cls(**config)

    @property
    def enabled_terms(self) -> tuple[str, ...]:
        """The terms with a non-zero weight, the only ones computed."""
        return tuple(name for name in TERMS if self.weights[name] > 0)

    def _read_keys(self) -> list[NestedKey]:
        return [key for name in self.enabled_terms for key in self.terms[name].in_keys]

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        for term in self.terms.values():
            accepted = {f.name for f in fields(term._AcceptedKeys)}
            term.set_keys(**{key: value for key, value in kwargs.items() if key in accepted})

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out: dict[str, torch.Tensor] = {}
        for name in self.enabled_terms:
            weight = self.weights[name]
            for key, value in self.terms[name](tensordict).items():
                if key.startswith("loss_"):
                    out[key] = weight * value
                    out["unweighted_" + key.removeprefix("loss_")] = value.detach()
                else:
                    out[key] = value
        return TensorDict(out, batch_size=[])
