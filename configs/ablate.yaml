# idol-rl ablate: the IDOL paper's ablations as switches of configs/model, each variant run
# over the same seeds on the same data by the sweep machinery (idol-rl sweep), reported as one
# table in the paper's layout: rows = variant, columns = PDMS mean ± 95% interval (Student-t
# over seeds), the sub-metrics, the difference to the default planner paired over seeds, and
# the wall time. Variants whose overrides are equal run once (IDM + 2 iterations, dual branch
# and MLN fusion are all the default planner). Every key is read; an unknown key is an error.
#   idol-rl ablate
#   idol-rl ablate variants=[no_idm,no_closed_loop,iterations_2] seeds=[0,1]
#   idol-rl ablate 'pretrain=["train.steps=50","data.test_scenes=96"]'
run_dir: runs/ablate/default   # report.md, report.json, variants/<overrides>/seed_<s>/pretrain
seeds: [0, 1, 2]               # the model / sampling seeds of every variant
variants: null                 # null: every row below, in order; or a list of row names
pretrain: []                   # overrides of every variant's `idol-rl pretrain` (sizes that fit your machine)

# name -> label (the paper's row), paper_pdms (navtest PDMS the IDOL paper reports for that row,
# spec/MODEL_AND_LOSSES.md), overrides (pretrain overrides, on top of `pretrain` above)
rows:
  no_idm:
    label: no IDM
    paper_pdms: 87.3
    overrides: [model.idm.enabled=false, model.refinement.iterations=0]
  no_closed_loop:
    label: IDM, no closed loop (1 iteration)
    paper_pdms: 89.2
    overrides: [model.refinement.iterations=1]
  iterations_2:
    label: IDM + 2 iterations
    paper_pdms: 90.0
    overrides: []
  iterations_3:
    label: IDM + 3 iterations
    paper_pdms: 89.4
    overrides: [model.refinement.iterations=3]
  frames_4:
    label: IDM on 4 frames
    paper_pdms: 89.6
    overrides: [model.idm.frames=4]
  spatial_only:
    label: spatial only (no global branch)
    paper_pdms: 89.5
    overrides: [model.refinement.global_branch=false]
  global_only:
    label: global only (no spatial branch)
    paper_pdms: 89.3
    overrides: [model.refinement.spatial_branch=false]
  dual_branch:
    label: dual branch
    paper_pdms: 90.0
    overrides: []
  future_state_only:
    label: future state only
    paper_pdms: 88.6
    overrides: [model.idm.transition=future_state_only]
  latent_difference:
    label: latent difference instead of IDM
    paper_pdms: 89.0
    overrides: [model.idm.transition=latent_difference]
  additive_fusion:
    label: additive fusion
    paper_pdms: 89.5
    overrides: [model.refinement.global_fusion=additive]
  concat_fusion:
    label: concat-MLP fusion
    paper_pdms: 89.8
    overrides: [model.refinement.global_fusion=concat_mlp]
  mln_fusion:
    label: MLN fusion
    paper_pdms: 90.0
    overrides: []
