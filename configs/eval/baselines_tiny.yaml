# foresight evaluate --config configs/eval/baselines_tiny.yaml --features F --splits S --rollouts R --output_dir O
# Every baseline of foresight_pl.baselines (SAFE, FAIL-Detect, RND, Gauge-style, probes) beside every detector
# head, on identical splits and calibration, at CPU-test scale on the tiny features of the demo pipeline
# (`foresight demo --stages data,predictor,extract`). Official hyper-parameters are the code defaults
# (docs/baselines.md); the `args` below shrink widths and epochs so that 3 folds finish in minutes on 2 cores.
features: demo_output/features      # feature shards (features_io format: index.json + features-*.tar)
splits: demo_output/rollouts/splits.json  # split file of `foresight data split` (3 folds; train/val/calib 6:1:1)
rollouts: demo_output/rollouts      # rollout shards: action chunks (RND-OtAt, SAFE RND), frames (pixels, figures)
output_dir: demo_output/eval_baselines  # results.md/csv/json, paper_table.md, sweep.csv, scores.jsonl, run.json
folds: [0, 1, 2]                    # rounds to run; round r trains/calibrates on the other folds, tests on fold r
alphas: [0.02, 0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50, 0.60, 0.70, 0.80, 0.90]  # paper grid
quantile: finite_sample             # band quantile: finite_sample (⌈(n+1)(1−α)⌉-th, guarantee) | linear (reference code)
methods:                            # the Foresight heads (as configs/demo/eval.yaml: width 64)
  - {head: mlp, features: predicted, head_args: {hidden_dim: 64}}          # per-call MLP on z_p
  - {head: lstm, features: predicted, head_args: {hidden_dim: 64}}         # LSTM on z_p
  - {head: transformer, features: predicted, head_args: {hidden_dim: 64, ff_dim: 256}}  # the paper's method
  - {head: mlp, features: hidden, head_args: {hidden_dim: 64}}             # ablation: the same heads on z_h
  - {head: lstm, features: hidden, head_args: {hidden_dim: 64}}
  - {head: transformer, features: hidden, head_args: {hidden_dim: 64, ff_dim: 256}}
baselines:                          # name: registry key; features: auto = policy if the shards carry it, else hidden
  # SAFE-MLP: per-call MLP, cumulative score; official: hidden 256, 1000 epochs, lr 1e-3, batch 512 (sweep: true
  # runs SAFE's lr × λ_reg grid, picked by val ROC-AUC); here width 64, 150 epochs, val every 10 epochs.
  - {name: safe_mlp, features: auto, args: {hidden_dim: 64, epochs: 150, batch_size: 16, eval_every: 10}}
  # SAFE-LSTM: 1-layer LSTM, per-call BCE; official lr 3e-4; here width 64, 60 epochs.
  - {name: safe_lstm, features: auto, args: {hidden_dim: 64, epochs: 60, batch_size: 16, lr: 1.0e-3, eval_every: 10}}
  # FAIL-Detect RND-OtAt: UNet pair over the action chunk A_t (from the rollouts) conditioned on O_t, success-only.
  # Official UNet [256, 512, 1024], 200 epochs, lr 1e-4, batch 128; here the small UNet below.
  - name: rnd_otat                  # registry key
    features: auto                  # policy embedding where the shards carry one, else z_h
    args: &unet                     # the small UNet and training settings, reused by the UNet entries below
      down_dims: [32, 64]           # UNet widths per level (official [256, 512, 1024])
      step_embed_dim: 32            # diffusion-step embedding width (official 128)
      epochs: 12                    # passes over the training calls (official 200)
      batch_size: 256               # calls per step (official 128)
      lr: 2.0e-3                    # Adam (official 1e-4, for 200 epochs)
  # FAIL-Detect logpZO: flow net on O_t (pseudo-sequence of in_dim columns; official 10, the tiny policy
  # embedding is 16-D), success-only.
  - {name: logpzo, features: auto, args: {<<: *unet, in_dim: 4}}
  # SAFE's logpZO adaptation: success and failure flow nets, score difference.
  - {name: safe_logpzo, features: auto, args: {<<: *unet, in_dim: 4}}
  # SAFE's RND: success and failure predictors; reproduce_padding_bug: false = actions used correctly (default).
  - {name: safe_rnd, features: auto, args: *unet}
  # The paper's adaptation when no policy embedding exists: SAFE and logpZO on the world model's z_h.
  - {name: safe_mlp, features: hidden, args: {hidden_dim: 64, epochs: 150, batch_size: 16, eval_every: 10}}
  - {name: safe_lstm, features: hidden, args: {hidden_dim: 64, epochs: 60, batch_size: 16, lr: 1.0e-3, eval_every: 10}}
  - {name: logpzo, features: hidden, args: {<<: *unet, in_dim: 8}}   # 96-D z_h -> 12 × 8 pseudo-sequence
  # RND (ReDiffuser-style MLP pair, orthogonal init) on z_h, success-only; official 100 epochs, lr 1e-4, batch 512.
  - {name: rnd, features: hidden, args: {hidden_dim: 128, out_dim: 64, epochs: 100, lr: 1.0e-3}}
  # Gauge-style: success-only Gaussian world model on z_h, running-max surprise, constant CP threshold.
  - {name: gauge, features: hidden, args: {hidden_dim: 64, epochs: 60}}
  # Surprise: the world model's own error ‖z_p(t−1) − z_h(t)‖²/D, scored by its departure from the calib successes'
  # per-call mean and std (direction both: |z|; above / below: one sign; auto: the sign with the better train + val
  # ROC-AUC), success-only, nothing trained; reads predicted+hidden (auto resolves to it).
  - {name: surprise, features: predicted+hidden, args: {direction: both}}
  # Reference probes (logistic regression; the fraction probes read a call located by the episode length:
  # not online). C: inverse L2 strength.
  - {name: probe_25, features: hidden, args: {C: 1.0}}
  - {name: probe_50, features: hidden, args: {C: 1.0}}
  - {name: probe_100, features: hidden, args: {C: 1.0}}
  - {name: probe_max, features: hidden, args: {C: 1.0}}
  - {name: probe_std_max, features: hidden, args: {C: 1.0}}
  # The per-call probe on area-pooled 8×8 RGB frames (pixels_grid), read from the rollouts.
  - {name: probe_max, features: pixels, args: {C: 1.0, pixels_grid: 8}}
detector:                           # training of every head (FailureDetectorModule + FeatureDataModule)
  max_epochs: 20                    # epochs per fold; best val/auroc kept
  batch_size: 16                    # episodes per batch (padded with a mask)
  lr: 1.0e-3                        # Adam learning rate (20 epochs instead of the paper's 300)
  weight_decay: 1.0e-2              # L2 λ on weight matrices (paper: 1e-2)
  module_args: {}                   # more FailureDetectorModule arguments, e.g. {early_weight: ramp}
  accelerator: cpu                  # cpu | gpu | auto
  num_workers: 0                    # DataLoader workers; features are in memory
  num_threads: 1                    # torch threads per fit (heads and baselines): 1 is fastest on a shared CPU
  seed: 0                           # same seed in every fold and method (also the baselines' seed)
predictor:                          # where the features come from
  mode: checkpoint                  # checkpoint: `features` was extracted once | per_fold: refit + re-extract per round
  fit_config: null                  # per_fold: predictor config
  extract_config: null              # per_fold: extraction config
  max_epochs: null                  # per_fold: override the predictor's epochs
figures: true                       # ROC, BalAcc vs α, T-det vs BalAcc, score curves over frame strips
figure_methods: null                # score-curve figures for these methods (null: the best balanced accuracy)
progress: true                      # one line per (fold, method) while it runs
