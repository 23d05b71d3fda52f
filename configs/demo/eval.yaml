# `foresight demo` stage 7, on top of configs/eval/cpu_small.yaml (what differs for the demo):
#   foresight evaluate --config configs/eval/cpu_small.yaml --config configs/demo/eval.yaml \
#       --features OUT/features --splits OUT/rollouts/splits.json --rollouts OUT/rollouts --output_dir OUT/eval
# Nine methods x 3 folds on 2 CPU cores: cpu_small.yaml's heads and training (standardised features, patience on
# val/auroc, calibrated rollout score), with fewer epochs for the demo's time budget. `foresight demo` runs three
# of the rows (transformer/predicted, binned_linear/predicted, binned_linear/pixels+edges: foresight_pl/demo.py
# DEMO_ROWS); `foresight demo --full` runs all nine.
# The detector keys below repeat cpu_small's small-data choices, so this overlay gives them on top of
# configs/eval/tiny.yaml too.
methods:
  - {head: mlp, features: predicted, head_kwargs: {hidden_dim: 64}}                      # --full
  - {head: lstm, features: predicted, head_kwargs: {hidden_dim: 64}}                     # --full
  - {head: transformer, features: predicted, head_kwargs: {hidden_dim: 64, ff_dim: 256}}
  - {head: mlp, features: hidden, head_kwargs: {hidden_dim: 64}}                         # --full
  - {head: lstm, features: hidden, head_kwargs: {hidden_dim: 64}}                        # --full
  - {head: transformer, features: hidden, head_kwargs: {hidden_dim: 64, ff_dim: 256}}    # --full
  # one linear read-out per 1/8 rollout, fitted by full-batch L-BFGS and refitted on train + val, its per-call
  # score smoothed causally with a = 0.3, cross-fitted in 5 parts so the band rests on every non-test success
  # (as cpu_small)
  - head: binned_linear
    features: predicted
    head_kwargs: {num_bins: 8}
    detector: {batch_size: 4096, weight_decay: 1.0e-4, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
  - head: binned_linear          # --full
    features: hidden
    head_kwargs: {num_bins: 8}
    detector: {batch_size: 4096, weight_decay: 1.0e-4, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
  # the same head on the frame's 8 x 8 pooled colour and colour edges (not the world model: a direct view of the
  # frame, docs/results.md#frame-kinds-pixels-and-edges; on the demo's mixed set 0.805 against 0.697 on z_p)
  - head: binned_linear
    features: pixels+edges
    head_kwargs: {num_bins: 8}
    detector: {batch_size: 4096, weight_decay: 1.0e-4, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
baselines: []                      # the heads only (cpu_small's surprise rows: `foresight evaluate` on cpu_small)
detector:
  max_epochs: 40                   # epochs per fit at most (cpu_small: 60); the best val/auroc epoch is kept
  patience: 10                     # stop after 10 epochs without a better val/auroc (cpu_small: 15)
  module_args: {standardize: true, max_loss_weight: 0.0}   # standardised inputs, per-call loss (as cpu_small)
  rollout_score: calibrated        # ROC-AUC of the per-call standardised score (as cpu_small; alarms unchanged)
modulation: std                    # band: pointwise std over set A (as cpu_small; reference: tfunc)
split_fraction: 0.5                # with band_scheme split: half the successes give μ_t, σ_t (as cpu_small; reference: 0.3)
band_scheme: jackknife             # every calibration success gives μ_t, σ_t and a leave-one-out score (as cpu_small; reference: split)
figure_methods: [binned_linear/predicted]  # the qualitative figure (score, band, frames) of the best head on z_p
jobs: 2                            # fits side by side in 2 processes (one torch thread each): 2 cores, half the wall time
