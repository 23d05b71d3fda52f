# Overlay on configs/eval/cpu_small.yaml for a few hundred rollouts (~600 measured; docs/results.md#sim-tasks-600-rollouts-each-few_hundred_rollouts):
#   foresight evaluate --config configs/eval/cpu_small.yaml --config configs/eval/overlays/few_hundred_rollouts.yaml ...
# What differs from cpu_small (built for ~100-150 rollouts), each measured on 600 sim rollouts per task:
# binned_linear gets 16 bins and no score smoothing (ROC-AUC up on 6 of 6 z cells; smoothing lowered BalAcc on
# two of three tasks at this size), and every head is refitted on train + val for its selected epoch count (the
# Adam heads: 31 of 36 cells up with ~100 val rollouts; with ~25 it did not help them). The band stays std / 0.5.
# For z_p / z_h (384 dims): on 768-dim pooled pixels 16 bins lowered ROC-AUC by 0.01-0.03 (keep 8 there).
# The band goes back to the split (its finite-sample guarantee): with ~50 calibration successes per round the
# jackknife no longer helps (600 sim rollouts: BalAcc -0.014 ... +0.003, docs/results.md#the-band). For the same
# reason binned_linear is not cross-fitted here (cpu_small's cross_fit: 5 is dropped with its method list): the
# calib part already holds ~50 successes; measured at 600 (stack, bins; 8 x 8 kinds) cross-fitting was level on
# average (BalAcc +0.003, each task's best row +0.01-0.02) at 5x the fits (docs/results.md#cross-fitting).
head_defaults:                      # replaces cpu_small's whole table (a later --config replaces it, keys do not merge)
  mlp: {head_kwargs: {hidden_dim: 64}}                     # the Adam heads as in cpu_small
  lstm: {head_kwargs: {hidden_dim: 64}}                    # LSTM width 64
  transformer: {head_kwargs: {hidden_dim: 64, ff_dim: 256}}  # width 64, feed-forward 256
  # binned_linear: L-BFGS + refit as in cpu_small, the raw per-call score (no smoothing), not cross-fitted
  binned_linear:
    head_kwargs: {num_bins: 8}      # 8 read-outs on the pooled-frame kinds; z_p / z_h get 16 below
    detector:                       # overrides of the shared `detector`, for binned_linear only
      batch_size: 4096              # every training episode in one batch (full-batch L-BFGS)
      weight_decay: 1.0e-4          # L2 λ of the convex read-out
      patience: 8                   # L-BFGS epochs converge fast
      refit_on_val: true            # refit on train + val for the selected epoch count
      module_args: {optimizer: lbfgs}  # merged over the shared module_args; no score_smoothing
methods:                            # the whole list is replaced (YAML lists do not merge): cpu_small's thirteen methods
  - {head: mlp, features: predicted}
  - {head: lstm, features: predicted}
  - {head: transformer, features: predicted}
  - {head: mlp, features: hidden}
  - {head: lstm, features: hidden}
  - {head: transformer, features: hidden}
  - {head: binned_linear, features: predicted, head_kwargs: {num_bins: 16}}  # 16 read-outs on z_p / z_h
  - {head: binned_linear, features: hidden, head_kwargs: {num_bins: 16}}
  # the pooled frame alone, and z_p / z_h beside it, keep 8 bins (the measured best with pixels): z + pixels are
  # the settings that reached BalAcc ≥ 0.85 on all three sim tasks at 600 rollouts (docs/results.md#sim-tasks-600-rollouts-each-few_hundred_rollouts)
  - {head: binned_linear, features: pixels}
  - {head: binned_linear, features: predicted+pixels}
  - {head: binned_linear, features: hidden+pixels}
  # the colour edges alone and beside the pooled frame (cpu_small's rows, docs/results.md#frame-kinds-pixels-and-edges): 8 bins as
  # the pooled frame's; measured at 150 rollouts per task only, not at 600
  - {head: binned_linear, features: edges}
  - {head: binned_linear, features: pixels+edges}
band_scheme: split                  # sets A / B, half each (cpu_small's split_fraction 0.5 and std modulation)
detector:
  refit_on_val: true                # every head: retrain on train + val for the epoch count val/auroc selected
