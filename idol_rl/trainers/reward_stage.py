"""The reward stage of ``idol-rl pretrain``: the reward model alone, trained further on the
frozen trunk's outputs after the end-to-end steps (configs/pretrain.yaml ``reward_stage``).

Why it exists: after the end-to-end steps the metric heads underfit the training split (seed
1 of the default: chosen PDMS 74.7 on the train scenes against an oracle best-of-16 of 93.0,
no better than on the test split), and every further end-to-end step costs a pass through the
backbone, the world model and the refinement. The heads' inputs do not change while the
trunk is frozen, so they are computed once per training scene (eval mode, as at test time)
and the reward model trains on them for many cheap steps with the same L_sim as before
(:class:`~idol_rl.objectives.SimRewardLoss` of ``loss.sim``, the metric cache's labels of
the scored anchors).

Measured (the default pretrain of seeds 0, 1, 2, 200 test scenes, 1,200 steps at lr 1e-3,
about 90-120 s): the heads fit better (DAC Brier 0.099 -> 0.067-0.082, comfort 0.058 ->
0.023-0.031, DAC within-scene AUC up) but the selection does not improve: test PDMS 78.4 ->
76.3, 73.2 -> 76.1, 76.8 -> 73.9, and in every seed highway_sparse falls (84-88 -> 72-75:
off-road picks of a long straight anchor that leaves the road only in simulation or beyond
the 32 m BEV view) and roundabouts fall (94-96 -> 88-90: slower picks). On 40 held-out train scenes (stage on the other 120) the chosen PDMS did not
rise either (77.3 before, 69.6-77.3 over 300-2,400 steps). So it is off by default
(``reward_stage.steps`` 0); docs/experiments.md ("The reward stage") has the table.
"""

from __future__ import annotations

import torch
from omegaconf import DictConfig
from tensordict import TensorDict, TensorDictBase
from tqdm import tqdm

from idol_rl.collectors import INDEX_KEY
from idol_rl.device import module_device, to_device
from idol_rl.evaluation.agents import scene_batches
from idol_rl.modules import IDOLPlanner
from idol_rl.objectives import IDOLLoss
from idol_rl.trainers.common import freeze_batchnorm

#: the planner key of the anchor vocabulary L_sim checks its labels against
ANCHOR_KEY = ("plan", "anchor")


@torch.no_grad()
def reward_inputs(planner: IDOLPlanner, scenes: TensorDictBase, features: TensorDictBase, *, batch_size: int = 16) -> TensorDict:
    """[N] the reward model's input entries on every scene, as the planner in eval mode
    passes them (the trunk's latents, the scored trajectories expanded to [N, K, 8, 3], the
    BEV prediction when the heads read it)."""
    captured: list[TensorDictBase] = []
    sizes: list[int] = []  # scenes per batch: the reward model's inputs hold some entries once per batch ([1, K, ...])
    hook = planner.reward.register_forward_pre_hook(lambda module, args: captured.append(args[0].select(*module.in_keys).clone()))
    was_training = planner.training
    planner.eval()
    try:
        for batch in scene_batches(scenes, features, batch_size, keys=planner.in_keys):
            sizes.append(int(batch.batch_size[0]))
            planner(to_device(batch, module_device(planner)))
    finally:
        hook.remove()
        planner.train(was_training)
    rows = []
    for td, b in zip(captured, sizes, strict=True):
        for key in td.keys(include_nested=True, leaves_only=True):
            value = td.get(key)
            if value.shape[0] != b:  # shared by the batch ([1, K, ...]): one copy per scene
                td.set(key, value.expand(b, *value.shape[1:]).clone())
        td.batch_size = [b]
        rows.append(td)
    return torch.cat(rows)


def train_reward_stage(planner: IDOLPlanner, scenes: TensorDictBase, features: TensorDictBase, rows: TensorDictBase,
                       cfg: DictConfig, *, seed: int, progress: bool = False) -> list[dict[str, float]]:
    """Train ``planner.reward`` alone for ``cfg.reward_stage.steps`` AdamW steps (lr
    ``reward_stage.lr``, ``reward_stage.batch_size`` scenes a step, BatchNorm statistics
    frozen) on its inputs over the train split, against the labels of the metric cache's rows
    ``rows`` (:func:`~idol_rl.collectors.metric_cache.load_metric_cache`) with L_sim as
    ``cfg.loss.sim`` configures it. Deterministic given ``seed``. Returns the per-step losses."""
    stage = cfg.reward_stage
    steps, lr, batch = int(stage.steps), float(stage.lr), int(stage.batch_size)
    if steps < 0 or batch < 1 or not lr > 0:
        raise ValueError(f"reward_stage: steps must be >= 0, batch_size >= 1 and lr > 0; got steps={steps}, "
                         f"batch_size={batch}, lr={lr}")
    if steps == 0:
        return []
    if planner.active_reward_candidates != "anchor" or planner.eval_reward_candidates != "anchor":
        raise ValueError("reward_stage needs the reward heads to score the anchors (model reward_candidates=anchor): "
                         "its labels are the metric cache's scores of the anchors")
    inputs = reward_inputs(planner, scenes, features)
    labels = rows[rows.get(INDEX_KEY).argsort()]  # row i <-> scene i
    if not torch.equal(labels.get(INDEX_KEY), torch.arange(inputs.shape[0])):
        raise ValueError(f"reward_stage: the metric-cache rows do not cover the {inputs.shape[0]} train scenes one each")
    objective = IDOLLoss.from_config(cfg.loss)
    loss_fn, weight = objective.terms["sim"], objective.weights["sim"]
    if not weight > 0:
        raise ValueError("reward_stage.steps > 0 trains the metric heads with L_sim, but loss.weights.sim is 0")
    reward = planner.reward
    opt = torch.optim.AdamW(reward.parameters(), lr=lr, weight_decay=float(cfg.train.weight_decay))
    gen = torch.Generator().manual_seed(int(seed) + 104729)
    anchors = planner.anchors.unsqueeze(0)
    history = []
    reward.train()
    freeze_batchnorm(reward)
    bar = tqdm(range(steps), disable=not progress, desc="reward stage")
    try:
        for _ in bar:
            idx = torch.randint(0, inputs.shape[0], (batch,), generator=gen)
            out = reward(inputs[idx].clone())
            td = to_device(TensorDict({"candidates": labels[idx].get("candidates").to_tensordict()}, batch_size=[]), anchors.device)
            td.set(ANCHOR_KEY, anchors)
            for m in reward.metrics:
                td.set(("plan", "metric_logit", m), out.get(("plan", "metric_logit", m)))
            loss = weight * loss_fn(td)["loss_sim"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if float(cfg.train.grad_clip) > 0:
                torch.nn.utils.clip_grad_norm_(reward.parameters(), float(cfg.train.grad_clip))
            opt.step()
            history.append({"loss_reward_stage": float(loss.detach())})
            bar.set_postfix(sim=f"{history[-1]['loss_reward_stage']:.3f}")
    finally:
        bar.close()
    return history
