# Overlay on configs/eval/cpu_small.yaml: binned_linear reads each call's distance from the training successes of
# its stage beside the features (head_kwargs success_deviation; docs/detectors.md), with a 10x stronger L2 (the
# read-out is twice as wide):
#   foresight evaluate --config configs/eval/cpu_small.yaml --config configs/eval/overlays/success_deviation.yaml ...
# Measured at 150 sim rollouts per task (docs/results.md#opt-in-success_deviation), against cpu_small: ROC-AUC up on 13 of 15
# task x input cells (bins' best row 0.804 -> 0.843, upright's 0.912 -> 0.945) but stack's pooled frame, its best
# input, fell 0.938 -> 0.825. So it is an option to compare on your folds, not the default; the report's
# "Selected without the test fold" row and `foresight deploy --method auto` choose among the rows of one run.
head_defaults:                      # replaces cpu_small's whole table (a later --config replaces it, keys do not merge)
  mlp: {head_kwargs: {hidden_dim: 64}}                     # the Adam heads as in cpu_small
  lstm: {head_kwargs: {hidden_dim: 64}}                    # LSTM width 64
  transformer: {head_kwargs: {hidden_dim: 64, ff_dim: 256}}  # width 64, feed-forward 256
  # binned_linear as in cpu_small (L-BFGS, refit, score smoothing 0.3, cross-fitted in 5 parts), with each
  # call's distance from the stage's training successes beside the features and L2 λ 1e-3 (1e-4 in cpu_small)
  binned_linear:
    head_kwargs: {num_bins: 8, success_deviation: true}  # 8 read-outs, each also reading the success deviation
    detector:                       # overrides of the shared `detector`, for binned_linear only
      batch_size: 4096              # every training episode in one batch (full-batch L-BFGS)
      weight_decay: 1.0e-3          # 10x cpu_small's L2: the read-out is twice as wide
      patience: 8                   # L-BFGS epochs converge fast
      refit_on_val: true            # refit on train + val for the selected epoch count
      cross_fit: 5                  # cross-fitted calibration in 5 parts
      module_args: {optimizer: lbfgs, score_smoothing: 0.3}  # merged over the shared module_args
