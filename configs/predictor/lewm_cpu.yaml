# LeWM (LeWorldModel, docs/backbones.md) trained end to end from the pixels of ~150 rollouts on a 2-core CPU:
# the encoder, the action embedder and the predictor all learn (prediction MSE + 0.09 · SIGReg), no pretrained
# weights. Measured: docs/benchmarks.md (seconds per epoch) and docs/backbones.md (the benchmark).
#   foresight fit --config configs/predictor/lewm_cpu.yaml --data.shards DIR \
#       --model.init_args.backbone.init_args.action_dim A --model.init_args.backbone.init_args.chunk_len C
# Then extract with configs/extract/lewm_cpu.yaml (it rebuilds this backbone from the checkpoint).
seed_everything: 0                 # fixes the initialisation and SIGReg's random directions (same on every rank)
trainer:
  accelerator: cpu                 # sized for CPUs
  devices: 1                       # processes; 2 with strategy ddp runs two gloo ranks (per-rank BatchNorm)
  strategy: auto                   # "ddp" for several processes (the batch below is per process)
  precision: 32-true               # bf16 is slower on CPU
  max_epochs: 6                    # passes over the training clips; the checkpoint with the best val/loss_pred kept
  gradient_clip_val: 1.0           # clip the global gradient norm at 1 (official)
  log_every_n_steps: 10            # how often step losses and the LR are written
  num_sanity_val_steps: 0          # no sanity validation pass (saves time on 2 cores)
  enable_progress_bar: false       # quiet logs
  enable_model_summary: false      # no parameter table at start-up
  default_root_dir: runs/predictor_lewm_cpu   # where logs go
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger   # metrics.csv under save_dir/name/version_N
    init_args:
      save_dir: runs/predictor_lewm_cpu   # the logger's directory
      name: logs                   # metrics in save_dir/logs/version_N/metrics.csv
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/predictor_lewm_cpu/checkpoints   # fixed place: best.ckpt and last.ckpt
        monitor: val/loss_pred_vs_copy_last   # keep the epoch with the lowest held-out prediction error relative
        mode: min                  # to copy-last (the embedding space moves while it trains: raw MSEs of two epochs do not compare)
        save_top_k: 1              # keep one best checkpoint
        save_last: true            # ... and last.ckpt, which --ckpt_path resumes from
        filename: best             # best.ckpt
        enable_version_counter: false   # overwrite best.ckpt of an earlier run in the same dirpath
model:
  class_path: foresight_pl.predictor.module.ACPredictorModule
  init_args:
    backbone:
      class_path: foresight_pl.backbones.lewm.backbone.LeWMBackbone   # the entry-point name `lewm` works too
      init_args:
        preset: cpu                # 64 px, patch 8 (64 patches), width 96, 4 ViT layers (3 heads), predictor 3 layers (4 x 24)
        action_dim: 4              # YOUR data's action width; checked against index.json
        chunk_len: 8               # YOUR data's actions per chunk; one call's whole chunk is one action vector
        context_len: 4             # the predictor's window (learned positions over 4 calls), as at extraction
        dropout: 0.1               # predictor dropout (official)
        sigreg_weight: 0.09        # λ, the only loss weight (official)
        sigreg_projections: 256    # random directions per step (official 1024; 256 is 4x cheaper on a CPU)
        sigreg_knots: 17           # Epps–Pulley knots on [0, 3] (official)
        action_smoothed_dim: 10    # the action embedder's Conv1d width over the flattened chunk (official 10)
        checkpoint: null           # an official *_weights.ckpt to start from (same sizes); null = from scratch
    rollout_steps: 1               # unused by LeWM (one-step prediction); kept at 1 for the copy-last reference
    lr: 1.0e-3                     # peak learning rate (official 5e-5 at batch 128 for 100 epochs; few epochs here)
    start_lr: 1.0e-4               # learning rate at step 0 (linear warm-up to lr)
    final_lr: 0.0                  # cosine annealing to 0
    warmup_epochs: 1               # one epoch of linear warm-up
    weight_decay: 1.0e-3           # AdamW weight decay on weight matrices (official)
    betas: [0.9, 0.999]            # AdamW betas
    eps: 1.0e-8                    # AdamW epsilon
    save_encoder: true             # LeWM's encoder is trained: it must be in the checkpoint
data:
  class_path: foresight_pl.predictor.datamodule.RolloutDataModule
  init_args:
    shards: data/demo/rollouts     # rollout shards (index.json + *.tar); override with --data.shards
    clip_len: 5                    # K calls per clip: predictions for calls 1..4 from a 4-call window
    stride: null                   # null = clip_len: non-overlapping clips (2 cores cannot afford overlapping ones)
    batch_size: 32                 # clips per process (SIGReg's statistic is over the batch)
    num_workers: 0                 # decode in the main process: on a small shared CPU a worker only competes
    round: 0                       # cross-validation round: fold 0 is the test set and is never read
    train_parts: [train, calib]    # all non-test episodes but the held-out ones
    val_parts: [val]               # held-out episodes for the validation loss, each clip once
    short_episodes: error          # an episode shorter than clip_len stops the run with its id
    shuffle_buffer: 256            # clips in the shuffle buffer
