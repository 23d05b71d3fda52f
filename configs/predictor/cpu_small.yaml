# Starting point for your own small data on a CPU (~100 rollouts, no GPU): the tiny V-JEPA 2 encoder
# (frozen, random weights from seed_everything) and a small AC predictor that starts AS the copy-last-frame
# predictor (predictor_init: copy_last, so z_p is never worse than "nothing changes" at the start) and trains
# long enough to move past it. Measured against configs/predictor/tiny.yaml in docs/results.md#predictor-and-latents.
# The paper's configuration stays in configs/predictor/{libero_long,...}.yaml; tiny.yaml is the demo's.
# Set your data's action width and chunk length (checked against index.json before training):
#   foresight fit --config configs/predictor/cpu_small.yaml --data.shards DIR \
#       --model.init_args.backbone.init_args.action_dim 7 --model.init_args.backbone.init_args.chunk_len 8
# Then extract with configs/extract/cpu_small.yaml (it rebuilds this backbone from the checkpoint).
seed_everything: 0                 # fixes the random tiny encoder and the predictor init (same on every rank)
trainer:
  accelerator: cpu                 # the tiny model is meant for CPUs
  devices: 1                       # processes; 2 with strategy ddp runs two gloo ranks
  strategy: auto                   # "ddp" for several processes (the batch below is per process)
  precision: 32-true               # "bf16-mixed" also works on CPU but is slower there
  max_epochs: 20                   # passes over the training clips; best val/loss kept (docs/results.md#predictor-and-latents)
  gradient_clip_val: 1.0           # clip the global gradient norm at 1
  log_every_n_steps: 10            # how often step losses and the LR are written
  num_sanity_val_steps: 0          # no sanity validation pass (saves time on 2 cores)
  enable_progress_bar: false       # quiet logs for the demo
  enable_model_summary: false      # no parameter table at start-up
  default_root_dir: runs/predictor_cpu_small   # where logs go
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger   # metrics.csv under save_dir/name/version_N
    init_args:
      save_dir: runs/predictor_cpu_small   # the logger's directory
      name: logs                       # metrics in save_dir/logs/version_N/metrics.csv
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/predictor_cpu_small/checkpoints   # fixed place: best.ckpt and last.ckpt
        monitor: val/loss          # keep the checkpoint with the lowest held-out loss ...
        mode: min                  # lower val/loss is better
        save_top_k: 1              # keep one best checkpoint
        save_last: true            # ... and last.ckpt, which --ckpt_path resumes from
        filename: best             # best.ckpt
        enable_version_counter: false   # overwrite best.ckpt of an earlier run in the same dirpath
model:
  class_path: foresight_pl.predictor.module.ACPredictorModule
  init_args:
    backbone:
      class_path: foresight_pl.backbones.vjepa2.backbone.VJEPA2Backbone
      init_args:
        preset: tiny               # encoder: 2 layers, width 96, 3 heads, patch 16 at 64x64 (frozen)
        predictor_preset: tiny     # AC predictor: 2 layers ...
        predictor_width: 96        # ... widened to the encoder's 96 dims (copy_last needs width >= encoder width)
        predictor_heads: 3         # 32 dims per head, as the preset
        predictor_init: copy_last  # start as z_{t+1} = z_t; the paper's random init needs far more steps to reach it
        checkpoint: null           # no encoder file: random weights fixed by seed_everything
        action_dim: 4              # YOUR data's action width (4 = the synthetic demo); checked against index.json
        chunk_len: 8               # YOUR data's actions per chunk (8 = the synthetic demo); checked against index.json
        action_token: flatten      # one action token = Linear over the whole 8x4 chunk
        use_state: false           # no proprioception token
        context_len: 8             # window of 8 policy calls, as at extraction time
        img_size: 64               # frames are resized to 64x64 (16 patches); 128 costs 4x per frame
        pool_grid: 2               # z_h, z_p = means of the 2 x 2 quadrants (4 x 96 = 384 dims; 1 = the paper's global mean): docs/results.md#predictor-and-latents
    rollout_steps: 2               # n of the autoregressive rollout loss
    lr: 3.0e-4                     # peak learning rate: lower than tiny.yaml's 1e-3, which first pushes a copy_last start away from copy
    start_lr: 3.0e-5               # learning rate at step 0 (linear warm-up to lr)
    final_lr: 0.0                  # cosine annealing to 0
    warmup_epochs: 1               # one epoch of linear warm-up
    weight_decay: 0.04             # on weight matrices; biases and norms get none
    betas: [0.9, 0.999]            # AdamW betas
    eps: 1.0e-8                    # AdamW epsilon
    save_encoder: true             # keep the (random) encoder in checkpoints: there is no file to rebuild it from
data:
  class_path: foresight_pl.predictor.datamodule.RolloutDataModule
  init_args:
    shards: data/demo/rollouts     # rollout shards (index.json + *.tar); override with --data.shards
    clip_len: 8                    # K consecutive policy calls per training clip
    stride: null                   # null = clip_len: non-overlapping windows (plus one clip ending at the last call)
    batch_size: 16                 # clips per process
    num_workers: 0                 # decode in the main process: on a small shared CPU a worker only competes
    round: 0                       # cross-validation round: fold 0 is the test set and is never read
    train_parts: [train, calib]    # all non-test episodes but the held-out ones (DESIGN §3.3)
    val_parts: [val]               # held-out episodes for the validation loss, each clip once
    short_episodes: error          # an episode shorter than clip_len stops the run with its id ("skip" to leave it out)
    shuffle_buffer: 64             # clips in each worker's shuffle buffer
