# foresight evaluate --config configs/eval/lewm_cpu.yaml --features DIR --splits SPLITS --rollouts ROLLOUTS
# The LeWM rows (docs/backbones.md, "LeWM"): features from configs/extract/lewm_cpu.yaml (z_h = the projected CLS
# embedding, z_p = the predictor's next embedding, both 96-D, plus the 8 x 8 pooled frame), read by cpu_small's
# binned_linear head and settings, beside the pooled frame alone, surprise and FAIL-Detect (logpZO) on the same
# splits and bands. Split with `foresight data split DIR --ratios 4:2:2`, as cpu_small.
features: demo_output/features      # feature shards (features_io format: index.json + features-*.tar)
splits: demo_output/rollouts/splits.json  # split file of `foresight data split` (3 folds)
rollouts: demo_output/rollouts      # rollout shards: frames of the qualitative score-curve figures (null: no frames)
output_dir: demo_output/eval        # results.md/csv/json, sweep.csv, scores.jsonl, run.json, figures/, runs/
folds: [0, 1, 2]                    # rounds to run; round r trains/calibrates on the other folds, tests on fold r
alphas: [0.02, 0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50, 0.60, 0.70, 0.80, 0.90]  # paper grid
quantile: finite_sample             # band quantile: finite_sample (⌈(n+1)(1−α)⌉-th, guarantee) | linear (reference code)
modulation: std                     # band width σ_t: std (pointwise std over set A) | tfunc (reference); docs/results.md#the-band
split_fraction: 0.5                 # with band_scheme split: calib successes giving μ_t, σ_t (set A; the rest give q̂); 0.3 = reference
band_scheme: jackknife              # every calib success gives μ_t, σ_t and a leave-one-out score (docs/conformal.md; docs/results.md#the-band) | split (paper)
methods:                            # binned_linear rows of configs/eval/cpu_small.yaml (same head, same detector keys)
  - head: binned_linear             # LeWM z_p
    features: predicted
    head_kwargs: {num_bins: 8}
    detector: {batch_size: 4096, weight_decay: 1.0e-4, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
  - head: binned_linear             # LeWM z_h
    features: hidden
    head_kwargs: {num_bins: 8}
    detector: {batch_size: 4096, weight_decay: 1.0e-4, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
  - head: binned_linear             # the 8 x 8 pooled frame alone: the reference input
    features: pixels
    head_kwargs: {num_bins: 8}
    detector: {batch_size: 4096, weight_decay: 1.0e-4, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
  - head: binned_linear             # LeWM z_p beside the pooled frame (the CLS latent keeps what, the frame keeps where)
    features: predicted+pixels
    head_kwargs: {num_bins: 8}
    detector: {batch_size: 4096, weight_decay: 1.0e-4, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
baselines:                          # beside the heads, same splits and band settings (docs/baselines.md)
  # surprise: LeWM's own error e_t = mean_d (z_p(t−1) − z_h(t))², by its departure from the calib successes' per-call
  # mean and std, |z| (both) or one-sided with the sign chosen on train + val (auto); nothing is trained
  - {name: surprise, features: predicted+hidden, args: {direction: both}}
  - {name: surprise, features: predicted+hidden, args: {direction: auto}, label: Surprise auto (predicted+hidden)}
  # FAIL-Detect logpZO (success-only flow net on O_t): on the policy embedding the sim shards carry (auto), and on
  # LeWM's z_h (the paper's adaptation without one); the small UNet of configs/eval/baselines_tiny.yaml
  - name: logpzo                    # registry key
    features: auto                  # the policy embedding (16-D in the sim shards), else z_h
    args: &unet                     # small UNet: widths per level, step-embedding width, epochs, batch, Adam lr
      {down_dims: [32, 64], step_embed_dim: 32, epochs: 12, batch_size: 256, lr: 2.0e-3, in_dim: 4}
  - {name: logpzo, features: hidden, args: {<<: *unet, in_dim: 8}}   # 96-D z_h -> 12 × 8 pseudo-sequence
detector:                           # training of every detector (FailureDetectorModule + FeatureDataModule)
  max_epochs: 60                    # upper bound; patience below ends most fits earlier
  patience: 15                      # stop after 15 epochs without a better val/auroc (the best epoch is kept)
  batch_size: 16                    # episodes per batch (padded with a mask)
  lr: 1.0e-3                        # Adam learning rate
  weight_decay: 1.0e-2              # L2 λ on weight matrices (paper: 1e-2)
  module_args:                      # more FailureDetectorModule arguments
    standardize: true               # features standardised with the training calls' mean/std (z_h: small spread, large offsets)
    max_loss_weight: 0.0            # no max-score loss term: λ = 0.5 and 1.0 scored lower (docs/results.md#detector-training)
  ensemble: 1                       # K > 1: cross-validated ensemble of K heads on train + val parts (docs/evaluation.md)
  cross_fit: 1                      # K >= 3: cross-fitted calibration over train + val + calib (binned_linear rows: 5; docs/evaluation.md)
  train_only_weight: 0.1            # loss weight of a train-only rollout (another task: `data split --train-only-tasks`; tested tasks 1): 0.1 >= alone on bins, stack, upright; 1.0 costs stack 0.12 ROC-AUC (docs/results.md#opt-in-other-tasks-rollouts-as-train-only-data)
  refit_on_val: false               # true: retrain on train + val for the selected epoch count (Adam heads: helps from ~100 val rollouts; docs/results.md#a-few-hundred-rollouts)
  rollout_score: calibrated         # (s_t − μ_t)/σ_t by the calib successes before the max (ROC only; alarms unchanged) | raw: s_t (paper)
  accelerator: cpu                  # cpu | gpu | auto (one device per detector run)
  num_workers: 0                    # DataLoader workers; features are in memory, 0 is fastest
  num_threads: 1                    # torch threads per fit: small heads on a shared CPU are fastest with 1
  seed: 0                           # same seed in every fold and method
predictor:                          # where the features come from
  mode: checkpoint                  # checkpoint: `features` was extracted once | per_fold: refit + re-extract per round
  fit_config: null                  # per_fold: predictor config (e.g. configs/predictor/cpu_small.yaml)
  extract_config: null              # per_fold: extraction config (e.g. configs/extract/cpu_small.yaml)
  max_epochs: null                  # per_fold: override the predictor's epochs (null: keep the fit config's)
figures: true                       # ROC, BalAcc vs α, T-det vs BalAcc, score curves over frame strips
figure_methods: null                # score-curve figures for these methods (null: the best balanced accuracy)
progress: true                      # one line per (fold, method) while it runs
