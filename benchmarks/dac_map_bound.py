"""What a perfect BEV map would buy the planner's selection: the bound on DAC from a map's reach
and resolution.

For a pretrained checkpoint and a dataset split, the planner picks among its K candidates as
trained; then its DAC head is replaced, in the fused score, by a verdict read along each
candidate's tracked path (the path the reward heads read, ``model.reward.path_tracking``) from
the scene's BEV *target* (the true map, one-hot) rendered at several extents and resolutions:
``p_DAC = clip(1 - off-road evidence, 0.02, 0.98)`` (as the DAC logit the fusion reads), with the evidence of
``SemanticPathNet.evidence`` (largest off-road probability under the ego box's corners and
centre over the 41 tracked states). The other heads and the fusion weights stay as trained.
Rows: the planner as trained; the true DAC label in the head's place; the planner's own
predicted map (what it reads at test time, without the learned read-out); the true map at each
geometry. A map of this reach with perfect perception cannot beat its row.

    python benchmarks/dac_map_bound.py runs/pretrain/default runs/pretrain_data/highway_test_n200_s0

The last line is one JSON object {row: {"pdms": x100, "regret": x100}}.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import idol_rl  # noqa: F401  (before torch: it sets OMP_WAIT_POLICY, see idol_rl/__init__.py)

# isort: split
import torch
from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from idol_rl.data import load_scenes  # noqa: E402
from idol_rl.data.keys import NUM_BEV_CLASSES  # noqa: E402
from idol_rl.evaluation.agents import chosen_candidate, scene_batches  # noqa: E402
from idol_rl.modules.encoders import EGO_STATUS_KEY  # noqa: E402
from idol_rl.modules.reward import IMITATION_KEY, metric_key  # noqa: E402
from idol_rl.sensors.bev import bev_targets  # noqa: E402
from idol_rl.sensors.config import BEVConfig  # noqa: E402
from idol_rl.sensors.features import configured_sensors  # noqa: E402
from idol_rl.trainers.common import load_checkpoint, prepare_features, run_scorer, sensor_overrides  # noqa: E402
from idol_rl.trainers.finetune import planner_from_checkpoint  # noqa: E402

#: name -> (x range m, resolution m/px) of the true maps read; y is always [-32, 32] m
GEOMETRIES = {"true map 32 m, 1 m/px": ((0.0, 32.0), 1.0), "true map 32 m, 0.5 m/px": ((0.0, 32.0), 0.5),
              "true map 32 m, 0.25 m/px": ((0.0, 32.0), 0.25), "true map 64 m, 0.5 m/px": ((0.0, 64.0), 0.5),
              "true map 64 m, 0.25 m/px": ((0.0, 64.0), 0.25)}
Y_RANGE = (-32.0, 32.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="a pretraining run folder or its checkpoint.pt (model.reward.path_features=semantic)")
    ap.add_argument("dataset", help="a dataset folder with its feature cache at the checkpoint's sensor sizes")
    ap.add_argument("--batch-size", type=int, default=16)
    args = ap.parse_args()
    torch.set_num_threads(1)
    state = load_checkpoint(args.checkpoint)
    cfg = OmegaConf.create(state["config"])
    planner = planner_from_checkpoint(state, "anchor").eval()
    net = planner.reward.path_net
    if net is None:
        raise SystemExit(f"{args.checkpoint}: the reward heads read no path (model.reward.path_features must be semantic)")
    scorer = run_scorer(cfg)
    sensors = configured_sensors(sensor_overrides(OmegaConf.to_container(cfg.model)))
    scenes = load_scenes(Path(args.dataset))
    feats = prepare_features(Path(args.dataset), sensors, 1, False)
    fusion = planner.score_fusion
    rows: dict[str, list[torch.Tensor]] = {k: [] for k in ("oracle", "planner as trained", "true DAC label", "own predicted map",
                                                           *GEOMETRIES)}
    own = (net.x_range, net.y_range)
    for batch in scene_batches(scenes, feats, args.batch_size):
        with torch.no_grad():
            out = planner(batch.select(*planner.in_keys).clone())
            traj = out["plan", "trajectory"].float()  # [B, K, 8, 3]
            scores = scorer(batch, traj, pdm_closed=scorer.pdm_closed_states(batch))
            pdms = scores["pdms"].float()  # [B, K]
            b = torch.arange(traj.shape[0])
            imitation = out[IMITATION_KEY].float()
            logits = {m: out[metric_key(m)].float() for m in planner.metrics}
            rest = out["plan", "score"].float() - fusion.fuse(imitation, logits)  # the selection head's term (0 unless fine-tuned)

            def pick(p_dac: torch.Tensor, pdms=pdms, b=b, imitation=imitation, logits=logits, rest=rest) -> torch.Tensor:
                """The PDMS of the candidate the fused score picks with the DAC head's logit replaced by logit(p_dac)."""
                score = fusion.fuse(imitation, {**logits, "dac": torch.logit(p_dac.clamp(0.02, 0.98))}) + rest
                return pdms[b, score.argmax(-1)]

            rows["oracle"].append(pdms.max(-1).values)
            rows["planner as trained"].append(pdms[b, chosen_candidate(out)])
            rows["true DAC label"].append(pick(scores["dac"].float()))
            _, _, _, evidence = net.read_path(out["plan", "bev_logits"], traj, batch.get(EGO_STATUS_KEY))
            rows["own predicted map"].append(pick(1 - evidence[..., 0]))
            for name, (x_range, res) in GEOMETRIES.items():
                bev = BEVConfig(x_range_m=x_range, y_range_m=Y_RANGE, resolution_m=res)
                maps = torch.stack([bev_targets(batch[i], bev)["bev_semantic"] for i in range(traj.shape[0])]).long()
                logits = torch.nn.functional.one_hot(maps, NUM_BEV_CLASSES).permute(0, 3, 1, 2).float() * 30.0
                net.x_range, net.y_range = x_range, Y_RANGE
                try:
                    _, _, _, evidence = net.read_path(logits, traj, batch.get(EGO_STATUS_KEY))
                finally:
                    net.x_range, net.y_range = own
                rows[name].append(pick(1 - evidence[..., 0]))
    oracle = 100 * float(torch.cat(rows["oracle"]).mean())
    result = {}
    for name, values in rows.items():
        pd = 100 * float(torch.cat(values).mean())
        result[name] = {"pdms": round(pd, 2), "regret": round(oracle - pd, 2)}
        print(f"{name:26s} PDMS {pd:5.1f}  regret {oracle - pd:5.1f}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
