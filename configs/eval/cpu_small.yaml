# foresight evaluate --config configs/eval/cpu_small.yaml --features DIR --splits SPLITS --rollouts ROLLOUTS
# Starting point for small data on a CPU (~100 rollouts, no GPU), on features from configs/extract/cpu_small.yaml.
# The paper's protocol is unchanged (3 folds, α sweep, best-α selection); what differs from configs/eval/tiny.yaml
# is how each detector is trained and scored, every change measured in docs/results.md#what-each-setting-is-for. The paper's own settings
# stay in configs/eval/{libero_long,...}.yaml. Make the split with `foresight data split DIR --ratios 4:2:2`: with
# ~100 rollouts the paper's 6:1:1 leaves ~13 validation episodes, too few to select an epoch on.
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
head_defaults:                      # per head, what each of its methods below starts from (a method's own keys override)
  mlp: {head_kwargs: {hidden_dim: 64}}                     # width 64 for every Adam head
  lstm: {head_kwargs: {hidden_dim: 64}}                    # LSTM width 64
  transformer: {head_kwargs: {hidden_dim: 64, ff_dim: 256}}  # width 64, feed-forward 256
  # binned_linear: a linear read-out per 1/8 of a rollout (docs/results.md#the-binned_linear-head: best on the sim data), fitted to the
  # optimum of its convex loss by full-batch L-BFGS (all training episodes in one batch, L2 λ 1e-4), then refitted
  # on train + val for the selected epoch count; its score is the causal average s̃_t = 0.3·s_t + 0.7·s̃_{t−1} of
  # the per-call probability (score_smoothing; docs/results.md#score-smoothing: BalAcc up on every 150-rollout set; with a
  # few hundred rollouts configs/eval/overlays/few_hundred_rollouts.yaml turns it off). It is cross-fitted in 5
  # parts (cross_fit: 5; docs/evaluation.md): every non-test rollout calibrates the band once, scored by the one
  # member that never saw it, so the band rests on ~50 successes instead of the calib part's ~12
  # (docs/results.md#cross-fitting: BalAcc up on 13 of 15 cells at 150 rollouts).
  binned_linear:
    head_kwargs: {num_bins: 8}      # 8 read-outs per rollout
    detector:                       # overrides of the shared `detector` below, for binned_linear only
      batch_size: 4096              # every training episode in one batch (full-batch L-BFGS)
      weight_decay: 1.0e-4          # L2 λ of the convex read-out
      patience: 8                   # L-BFGS epochs converge fast
      refit_on_val: true            # refit on train + val for the selected epoch count
      cross_fit: 5                  # cross-fitted calibration in 5 parts
      module_args: {optimizer: lbfgs, score_smoothing: 0.3}  # merged over the shared module_args
methods:                            # heads × feature kinds ("a+b": concatenated per call), identical splits
  - {head: mlp, features: predicted}
  - {head: lstm, features: predicted}
  - {head: transformer, features: predicted}
  - {head: mlp, features: hidden}
  - {head: lstm, features: hidden}
  - {head: transformer, features: hidden}
  - {head: binned_linear, features: predicted}
  - {head: binned_linear, features: hidden}
  # the same head on the 8 x 8 pooled frame alone (features from configs/extract/cpu_small.yaml, which writes
  # `pixels`): a reference input, not the world model; docs/results.md#frame-kinds-pixels-and-edges: the best ROC-AUC at 150 sim
  # rollouts on two of three tasks (on the third z is better)
  - {head: binned_linear, features: pixels}
  # ... and on z_p / z_h beside the pooled frame (docs/results.md#frame-kinds-pixels-and-edges: BalAcc ≥ 0.85 on every sim task from
  # ~600 rollouts, level with z alone at 150)
  - {head: binned_linear, features: predicted+pixels}
  - {head: binned_linear, features: hidden+pixels}
  # ... and on the frame's colour edges (`edges`: the colour structure tensor averaged over 8 x 8 cells, which
  # configs/extract/cpu_small.yaml writes; docs/results.md#frame-kinds-pixels-and-edges: a cube in a bin of another colour changes
  # hue where one in its own bin changes brightness, which cell means blur away), alone and beside the pooled
  # frame: at 150 sim rollouts bins 0.80 -> 0.94 (BalAcc 0.76 -> 0.90); stack 0.925, upright 0.942, level with the
  # pooled frame there
  - {head: binned_linear, features: edges}
  - {head: binned_linear, features: pixels+edges}
baselines:                          # methods beside the heads, same splits and band settings (docs/baselines.md)
  # surprise: the world model's own error e_t = mean_d (z_p(t−1) − z_h(t))², scored by its departure from the calib
  # successes' per-call mean and std, |z| (direction: both); raw error can be LOWER on failures (successes move
  # objects, failures often stall; issue 31), so the departure, not the size, is the score. Nothing is trained.
  - {name: surprise, features: predicted+hidden, args: {direction: both}}
  # ... one-sided, the sign (above | below) chosen by the train + val rollouts' ROC-AUC, never by the test fold
  - {name: surprise, features: predicted+hidden, args: {direction: auto}, label: Surprise auto (predicted+hidden)}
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
