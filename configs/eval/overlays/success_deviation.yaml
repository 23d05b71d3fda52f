# Overlay on configs/eval/cpu_small.yaml: binned_linear reads each call's distance from the training successes of
# its stage beside the features (head_args success_deviation; docs/detectors.md), with a 10x stronger L2 (the
# read-out is twice as wide):
#   foresight evaluate --config configs/eval/cpu_small.yaml --config configs/eval/overlays/success_deviation.yaml ...
# Measured at 150 sim rollouts per task (docs/quality.md round 10), against cpu_small: ROC-AUC up on 13 of 15
# task x input cells (bins' best row 0.804 -> 0.843, upright's 0.912 -> 0.945) but stack's pooled frame, its best
# input, fell 0.938 -> 0.825. So it is an option to compare on your folds, not the default; the report's
# "Selected without the test fold" row and `foresight deploy --method auto` choose among the rows of one run.
methods:                            # replaces cpu_small's whole list (YAML lists do not merge): the same thirteen methods
  - {head: mlp, features: predicted, head_args: {hidden_dim: 64}}
  - {head: lstm, features: predicted, head_args: {hidden_dim: 64}}
  - {head: transformer, features: predicted, head_args: {hidden_dim: 64, ff_dim: 256}}
  - {head: mlp, features: hidden, head_args: {hidden_dim: 64}}
  - {head: lstm, features: hidden, head_args: {hidden_dim: 64}}
  - {head: transformer, features: hidden, head_args: {hidden_dim: 64, ff_dim: 256}}
  # binned_linear: a linear read-out per 1/8 of a rollout (docs/quality.md: best on the sim data), fitted to the
  # optimum of its convex loss by full-batch L-BFGS (all training episodes in one batch, L2 λ 1e-3 here, 1e-4 in cpu_small), then refitted
  # on train + val for the selected epoch count; its score is the causal average s̃_t = 0.3·s_t + 0.7·s̃_{t−1} of
  # the per-call probability (score_smoothing; docs/quality.md round 5: BalAcc up on every 150-rollout set; with a
  # few hundred rollouts configs/eval/overlays/few_hundred_rollouts.yaml turns it off). It is cross-fitted in 5
  # parts (cross_fit: 5; docs/evaluation.md): every non-test rollout calibrates the band once, scored by the one
  # member that never saw it, so the band rests on ~50 successes instead of the calib part's ~12 (docs/quality.md
  # round 8: BalAcc up on 13 of 15 cells at 150 rollouts). The `detector:` keys override the shared ones below
  # for it only.
  - head: binned_linear
    features: predicted
    head_args: {num_bins: 8, success_deviation: true}
    detector: {batch_size: 4096, weight_decay: 1.0e-3, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
  - head: binned_linear
    features: hidden
    head_args: {num_bins: 8, success_deviation: true}
    detector: {batch_size: 4096, weight_decay: 1.0e-3, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
  # the same head on the 8 x 8 pooled frame alone (features from configs/extract/cpu_small.yaml, which writes
  # `pixels`): a reference input, not the world model; docs/quality.md round 7: the best ROC-AUC at 150 sim
  # rollouts on two of three tasks (on the third z is better)
  - head: binned_linear
    features: pixels
    head_args: {num_bins: 8, success_deviation: true}
    detector: {batch_size: 4096, weight_decay: 1.0e-3, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
  # ... and on z_p / z_h beside the pooled frame (docs/quality.md round 6: BalAcc ≥ 0.85 on every sim task from
  # ~600 rollouts, level with z alone at 150)
  - head: binned_linear
    features: predicted+pixels
    head_args: {num_bins: 8, success_deviation: true}
    detector: {batch_size: 4096, weight_decay: 1.0e-3, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
  - head: binned_linear
    features: hidden+pixels
    head_args: {num_bins: 8, success_deviation: true}
    detector: {batch_size: 4096, weight_decay: 1.0e-3, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
  # ... and on the colour edges, alone and beside the pooled frame (docs/quality.md round 11)
  - head: binned_linear
    features: edges
    head_args: {num_bins: 8, success_deviation: true}
    detector: {batch_size: 4096, weight_decay: 1.0e-3, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
  - head: binned_linear
    features: pixels+edges
    head_args: {num_bins: 8, success_deviation: true}
    detector: {batch_size: 4096, weight_decay: 1.0e-3, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
