# Failure detector for small data (ours, not the paper's): one linear read-out per 1/8 of a rollout
# (binned_linear, docs/detectors.md) on standardised z_p, fitted as in configs/eval/cpu_small.yaml (full-batch L-BFGS
# to the optimum of its convex loss; `foresight evaluate` also refits it on train + val), then the functional
# conformal band fitted on the calibration successes at fit end.
#   foresight fit --config configs/detector/binned_linear.yaml --data.features_dir DIR --data.splits FILE [--data.round R]
# Writes runs/detector/binned_linear/logs/version_N/{checkpoints/best.ckpt, checkpoints/bands.json, metrics.csv, config.yaml};
# best.ckpt carries the bands under the key "foresight_bands" (foresight_pl.conformal.callback.load_bands reads both).
seed_everything: 0                 # same init and shuffling in every run (and on every rank)
trainer:
  accelerator: auto                # a GPU if there is one, else the CPU (the heads are small; both are fine)
  devices: 1                       # one device is plenty; under DDP every rank still fits the same bands
  max_epochs: 60                   # upper bound; the early stopping below ends most fits earlier
  log_every_n_steps: 1             # batches per epoch are few, so log every step
  num_sanity_val_steps: 0          # val/auroc needs the whole validation split, not a sanity batch
  enable_progress_bar: true        # episodes are few; the bar shows epochs and losses
  default_root_dir: runs/detector/binned_linear   # root of the run (checkpoints go under the logger's version dir)
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger   # metrics.csv (train/loss, val/loss, val/auroc per epoch)
    init_args:
      save_dir: runs/detector/binned_linear
      name: logs
  callbacks:
    - class_path: lightning.pytorch.callbacks.EarlyStopping
      init_args:
        monitor: val/auroc         # stop after 8 epochs (L-BFGS steps) without a better val/auroc (best kept below)
        mode: max                  # higher is better
        patience: 8                # as binned_linear in configs/eval/cpu_small.yaml
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/auroc         # model selection: ROC-AUC of the per-episode max score on the val split
        mode: max                  # higher is better
        save_top_k: 1              # keep only the best checkpoint ...
        filename: best             # ... as checkpoints/best.ckpt
        auto_insert_metric_name: false   # "val/auroc" would otherwise put a folder into the file name
    - class_path: foresight_pl.conformal.callback.ConformalCalibration
      init_args:
        alphas: [0.02, 0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50, 0.60, 0.70, 0.80, 0.90]   # paper's α grid
        quantile: finite_sample    # q̂ = the ⌈(n+1)(1−α)⌉-th smallest score (guarantee); "linear" = reference code
        modulation: std            # σ_t = pointwise std over set A (as cpu_small, docs/results.md#the-band); tfunc = FAIL-Detect/SAFE
        split_fraction: 0.5        # with scheme split: half the calibration successes give μ_t, σ_t, half give q̂ (reference 0.3)
        scheme: jackknife          # every success gives μ_t, σ_t and a leave-one-out score (as cpu_small; docs/conformal.md) | split
        seed: 0                    # seed of that split
        batch_size: 64             # episodes per scoring batch
model:
  class_path: foresight_pl.detectors.module.FailureDetectorModule
  init_args:
    head: binned_linear            # detector head by registry name (foresight plugins lists them)
    head_kwargs:                   # the head's arguments besides input_dim
      num_bins: 8                  # read-outs per rollout: bin k covers calls k*b .. (k+1)*b - 1, the last one the rest
      bin_calls: null              # b; null = ceil(median training length / num_bins), set when fit starts
      dropout: 0.0                 # input dropout (none: the read-out is linear and L2-regularised)
    input_dim: null                # null: taken from the features (data.feature_dim) when fit starts
    optimizer: lbfgs               # full-batch L-BFGS on loss + (weight_decay/2)·‖W‖² (docs/results.md#the-binned_linear-head) | adam (paper)
    lbfgs_iterations: 20           # L-BFGS iterations per epoch (one epoch = one L-BFGS step)
    lr: 1.0e-3                     # Adam's learning rate, used only with optimizer: adam (L-BFGS's line search sets its step)
    weight_decay: 1.0e-4           # L2 λ on the weight matrices (with adam: its coupled weight decay; paper 1e-2 for Adam)
    class_balance: true            # weight rollouts by N / (2 n_class) of the training split
    early_weight: ramp             # early-detection weighting of failure rollouts: none | ramp | decay
    early_ramp_start: 0.2          # ramp: weight of a failure's first call ...
    early_ramp_end: 0.5            # ... rising linearly to 1 at half the rollout, 1 after that
    early_decay_gain: 5.0          # decay: w = 1 + gain * exp(-rate * t/T) (SAFE's optional weighting)
    early_decay_rate: 3.0          # decay: its rate
    standardize: true              # features standardised with the training calls' mean/std (saved in the head)
    score_smoothing: 0.3           # score = causal average s̃_t = 0.3·s_t + 0.7·s̃_{t−1} of the per-call probability (bands on s̃); null = raw
data:
  class_path: foresight_pl.detectors.datamodule.FeatureDataModule
  init_args:
    features_dir: data/features    # feature shards from `foresight extract` (override with --data.features_dir)
    splits: null                   # split file from `foresight data split`; null = <features_dir>/splits.json
    round: 0                       # cross-validation round r: fold r is the test set
    kind: predicted                # detector input: predicted (z_p, the paper's choice) | hidden (z_h) | policy
    batch_size: 4096               # episodes per training batch: L-BFGS needs the whole training split in one (adam: 16)
    eval_batch_size: null          # episodes per val/calib/test batch; null = batch_size
    num_workers: 0                 # episodes are held in memory; workers would only add start-up time
