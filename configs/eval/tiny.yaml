# foresight evaluate --config configs/eval/tiny.yaml [--features DIR] [--output_dir DIR] [--detector.max_epochs N]
# The paper's protocol (3-fold CV, α sweep, best-α selection) at CPU-test scale on the tiny features of the
# demo pipeline (`foresight demo`, or synth -> fit configs/predictor/tiny.yaml -> extract configs/extract/tiny.yaml).
features: demo_output/features      # feature shards (features_io format: index.json + features-*.tar)
splits: demo_output/rollouts/splits.json  # split file of `foresight data split` (3 folds; train/val/calib 6:1:1)
rollouts: demo_output/rollouts      # rollout shards: frames of the qualitative score-curve figures (null: no frames)
output_dir: demo_output/eval        # results.md/csv/json, sweep.csv, scores.jsonl, run.json, figures/, runs/
folds: [0, 1, 2]                    # rounds to run; round r trains/calibrates on the other folds, tests on fold r
alphas: [0.02, 0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50, 0.60, 0.70, 0.80, 0.90]  # paper grid
quantile: finite_sample             # band quantile: finite_sample (⌈(n+1)(1−α)⌉-th, guarantee) | linear (reference code)
methods:                            # heads × feature kinds, all on identical splits
  - {head: mlp, features: predicted}          # per-call MLP on z_p (head_kwargs: {...} sets the head's arguments)
  - {head: lstm, features: predicted}         # 2-layer LSTM on z_p
  - {head: transformer, features: predicted}  # causal Transformer on z_p (the paper's method)
  - {head: mlp, features: hidden}             # ablation: the same heads on z_h
  - {head: lstm, features: hidden}
  - {head: transformer, features: hidden}
detector:                           # training of every detector (FailureDetectorModule + FeatureDataModule)
  max_epochs: 20                    # epochs per fold (paper: 300 on real benchmarks); best val/auroc kept
  batch_size: 16                    # episodes per batch (padded with a mask)
  lr: 1.0e-3                        # Adam learning rate; the paper's 1e-4 needs its 300 epochs, 20 need more
  weight_decay: 1.0e-2              # L2 λ on weight matrices (paper: 1e-2)
  module_args: {}                   # more FailureDetectorModule arguments, e.g. {early_weight: ramp}
  accelerator: cpu                  # cpu | gpu | auto (one device per detector run)
  num_workers: 0                    # DataLoader workers; features are in memory, 0 is fastest
  num_threads: 1                    # torch threads per fit: small heads on a shared CPU are fastest with 1
  seed: 0                           # same seed in every fold and method
predictor:                          # where the features come from
  mode: checkpoint                  # checkpoint: `features` was extracted once | per_fold: refit + re-extract per round
  fit_config: null                  # per_fold: predictor config (e.g. configs/predictor/tiny.yaml)
  extract_config: null              # per_fold: extraction config (e.g. configs/extract/tiny.yaml)
  max_epochs: null                  # per_fold: override the predictor's epochs (null: keep the fit config's)
figures: true                       # ROC, BalAcc vs α, T-det vs BalAcc, score curves over frame strips
figure_methods: null                # score-curve figures for these methods (null: the best balanced accuracy)
progress: true                      # one line per (fold, method) while it runs
