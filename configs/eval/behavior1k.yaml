# BEHAVIOR-1K (pi0.5 rollouts, the longest benchmark; paper Table 2): the paper's evaluation protocol.
#   foresight evaluate --config configs/eval/behavior1k.yaml
# Per round r: the AC predictor is fitted on every non-test episode (configs/predictor/behavior1k.yaml, --data.round r)
# and all episodes are re-extracted with it; then each detector is trained (300 epochs, batch 512, Adam 1e-4,
# L2 1e-2), selected on val/auroc, calibrated on the calibration successes over the paper's α grid, and tested.
# Needs GPUs (ViT-g encoder). For features you extracted once, set predictor.mode: checkpoint and `features`.
features: data/behavior1k/features         # checkpoint mode: the feature shards; per_fold: unused (each round extracts its own)
splits: data/behavior1k/rollouts/splits.json  # `foresight data split data/behavior1k/rollouts` (3 folds, 6:1:1)
rollouts: data/behavior1k/rollouts         # rollout shards: predictor training data per round and frames for the figures
output_dir: runs/eval/behavior1k           # report, scores.jsonl, per-fold checkpoints, per-fold predictors and features
folds: [0, 1, 2]                    # all three rounds
alphas: [0.02, 0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50, 0.60, 0.70, 0.80, 0.90]  # paper grid
quantile: finite_sample             # finite_sample carries the guarantee; linear reproduces the baselines' code
methods:                            # the paper's three heads on z_p (main table) and on z_h (latent ablation)
  - {head: mlp, features: predicted}
  - {head: lstm, features: predicted}
  - {head: transformer, features: predicted}
  - {head: mlp, features: hidden}
  - {head: lstm, features: hidden}
  - {head: transformer, features: hidden}
detector:                           # appendix "Failure detector architectures": shared hyper-parameters
  max_epochs: 300                   # training epochs (paper: 300)
  batch_size: 512                   # episodes per batch (paper: 512)
  lr: 1.0e-4                        # Adam learning rate (paper: 1e-4)
  weight_decay: 1.0e-2              # L2 regularisation λ (paper: 1e-2)
  module_args: {}                   # e.g. {early_weight: ramp}; see docs/detectors.md
  accelerator: gpu                  # one GPU per detector run (the heads are small)
  num_workers: 0                    # features are held in memory
  num_threads: null                 # torch default
  seed: 0                           # same seed for every method and fold
predictor:
  mode: per_fold                    # paper: the AC predictor of round r uses all non-test episodes of r
  fit_config: configs/predictor/behavior1k.yaml   # predictor recipe of this benchmark
  extract_config: configs/extract/vjepa2_vitg.yaml  # ViT-g extraction; action/chunk/preset keys follow fit_config
  max_epochs: null                  # keep the predictor config's 200 epochs
figures: true                       # ROC, BalAcc vs α, T-det vs BalAcc, score curves over frame strips
figure_methods: [transformer/predicted]  # score-curve figures for these methods (null: the best balanced accuracy)
progress: true                      # one line per (fold, method)
