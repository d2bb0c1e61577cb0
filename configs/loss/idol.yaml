# The IDOL objective (MODEL_AND_LOSSES.md, "Objective"), read by idol_rl.objectives.IDOLLoss.from_config:
#   L = w_off L_off + w_off_im L_off-im + w_im L_im + w_sim L_sim + w_map L_map
#       (+ w_policy L_policy + w_group_offset L_group_offset + w_group_selection L_group_selection + w_ref L_ref)
# Every key is read (tests/objectives/test_idol.py proves it); an unknown key is an error.
# A term of weight 0 is not computed and its input keys are not read.
# "off" is quoted: YAML 1.1 reads a bare off as the boolean false.

# Reduction over scenes of every term: mean | sum | none.
reduction: mean

# WoTE's weights; the last four terms are for reward fine-tuning (off in pretraining; configs/finetune.yaml sets them).
weights:
  "off": 1.0
  off_im: 0.1
  im: 1.0
  sim: 1.0
  map: 1.0
  policy: 0.0
  group_offset: 0.0
  group_selection: 0.0
  ref: 0.0

# L_off: winner-take-all offset L1. winner: nearest_anchor (24-D Euclidean) | best_score (simulator score).
"off":
  winner: nearest_anchor

# L_off-im: soft-target CE of the offset branch's score head; target softmax(-d / tau).
# WoTE: squared false, tau 1.0; Hydra-MDP: squared true, tau 0.5. candidates: anchor | candidate (anchor + offset; what d is measured on).
off_im:
  tau: 1.0
  squared: false
  candidates: anchor

# L_im: soft-target CE of the imitation reward head; same options.
im:
  tau: 1.0
  squared: false
  candidates: anchor

# L_sim: BCE of the sigmoid metric heads vs the simulator's sub-scores (soft targets).
# candidates: anchor (metric cache of the vocabulary) | candidate (online labels of anchor + offset, the planner's own candidates;
#   match the planner's reward_candidates).
# metrics: v1 | v2 | an explicit list. metric_weights: null (1.0 each) or per metric,
#   e.g. Hydra-MDP {nc: 3, dac: 3, ttc: 4, ep: 2, ddc: 1, lk: 2, tlc: 3}.
# match_atol: max |candidates.trajectory - the scored trajectories| (m, rad); null skips the check.
sim:
  candidates: anchor
  metrics: v1
  metric_weights: null
  match_atol: 1.0e-3

# L_map: BEV semantic CE (focal_gamma 0) or focal loss (focal_gamma 2); WoTE weights current 10, future 0.1.
map:
  focal_gamma: 0.0
  current_weight: 10.0
  future_weight: 0.1
  ignore_index: -100

# Selection policy: softmax(score / temperature) over the K candidates, advantages = PDMS normalised per scene.
policy:
  temperature: 1.0
  eps: 1.0e-6

# Group-relative offsets (GRPO): samples around each candidate, advantage normalised within its (scene, candidate) group.
# sigma / degree: the exploration Gaussian, std at t = 4 s and polynomial degree of its bends (must be the collector's:
#   finetune.yaml copies collector.exploration here).
# baseline: group (GRPO: the group's mean score) | candidate (the score of the candidate the samples are drawn around).
# positive_only: DiffusionDriveV2's clamp of the advantages at >= 0 (a bounded regression toward the better samples).
# clip_epsilon: PPO ratio clipping against the behaviour log-density, null: the plain policy gradient.
# safety_rule: DiffusionDriveV2's rule, samples with NC != 1 or DAC != 1 get advantage -1. eps: added to the group std.
group_offset:
  sigma: [0.5, 0.5, 0.05]
  degree: 2
  baseline: group
  positive_only: false
  clip_epsilon: null
  safety_rule: false
  eps: 1.0e-4

# Group-relative selection through the planner's selection logit (the fused score detached): softmax(score / temperature)
# over the scene's candidates, advantage of candidate k from reward: candidate (its own score) | sample_mean | sample_max.
group_selection:
  reward: candidate
  temperature: 1.0
  eps: 1.0e-6

# Reference (the pretrained planner, frozen): kl_coef x KL(pi_ref || pi) of the selection softmax(score / temperature),
# bc_coef x mean |offset - pretrained offset| (norm l1) or its square (l2).
ref:
  kl_coef: 1.0
  bc_coef: 1.0
  temperature: 1.0
  norm: l1
