# Tiny CPU AC predictor whose dimensions come from the data: `auto` is replaced by the shards' index.json
# (action_dim, chunk_len, state_dim, img_size = the short image side) before anything is built, so the same
# file trains on a 7-D LeRobot arm, a 9-D-state LIBERO file or the 4-D synthetic set without editing numbers.
#   foresight fit --config configs/predictor/auto.yaml --data.shards DIR
# Same model as tiny.yaml (V-JEPA 2 "tiny" encoder with random frozen weights, 2-layer AC predictor),
# with a state token and clips of 4 calls so that the tiny converter test sets fit. Sized for 2 CPU cores.
seed_everything: 0                 # fixes the random tiny encoder and the predictor init (same on every rank)
trainer:
  accelerator: cpu                 # the tiny model is meant for CPUs
  devices: 1                       # processes; 2 with strategy ddp runs two gloo ranks
  strategy: auto                   # "ddp" for several processes (the batch below is per process)
  precision: 32-true               # "bf16-mixed" also works on CPU but is slower there
  max_epochs: 2                    # passes over the training clips
  gradient_clip_val: 1.0           # clip the global gradient norm at 1
  log_every_n_steps: 10            # how often step losses and the LR are written
  num_sanity_val_steps: 0          # no sanity validation pass (saves time on 2 cores)
  enable_progress_bar: false       # quiet logs for the demo
  enable_model_summary: false      # no parameter table at start-up
  default_root_dir: runs/predictor_auto   # where logs go
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger   # metrics.csv under save_dir/name/version_N
    init_args:
      save_dir: runs/predictor_auto   # the logger's directory
      name: logs                       # metrics in save_dir/logs/version_N/metrics.csv
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/predictor_auto/checkpoints   # fixed place: best.ckpt and last.ckpt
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
        predictor_preset: tiny     # AC predictor: 2 layers, width 64, 2 heads
        checkpoint: null           # no encoder file: random weights fixed by seed_everything
        action_dim: auto           # A from index.json
        chunk_len: auto            # Hc from index.json
        action_token: flatten      # one action token = Linear over the whole Hc x A chunk
        use_state: true            # one proprioception token per call (the shards must have states)
        state_dim: auto            # S from index.json
        context_len: 4             # window of 4 policy calls, as at extraction time
        img_size: auto             # the short side of index.json's image_size (frames are centre-cropped square)
    rollout_steps: 2               # n of the autoregressive rollout loss
    lr: 1.0e-3                     # peak learning rate (higher than the paper's: tiny model, few steps)
    start_lr: 1.0e-4               # learning rate at step 0 (linear warm-up to lr)
    final_lr: 0.0                  # cosine annealing to 0
    warmup_epochs: 0.25            # a quarter of the first epoch
    weight_decay: 0.04             # on weight matrices; biases and norms get none
    betas: [0.9, 0.999]            # AdamW betas
    eps: 1.0e-8                    # AdamW epsilon
    save_encoder: true             # keep the (random) encoder in checkpoints: there is no file to rebuild it from
data:
  class_path: foresight_pl.predictor.datamodule.RolloutDataModule
  init_args:
    shards: data/demo/rollouts     # rollout shards (index.json + *.tar); override with --data.shards
    clip_len: 4                    # K consecutive policy calls per training clip
    stride: null                   # null = clip_len: non-overlapping windows (plus one clip ending at the last call)
    batch_size: 4                  # clips per process
    num_workers: 0                 # decode in the training process (tiny data)
    round: 0                       # cross-validation round: fold 0 is the test set and is never read
    train_parts: [train, calib]    # all non-test episodes but the held-out ones (DESIGN §3.3)
    val_parts: [val]               # held-out episodes for the validation loss, each clip once
    use_state: true                # yield states for the state token (must match the backbone's use_state)
    short_episodes: error          # an episode shorter than clip_len stops the run with its id ("skip" to leave it out)
    shuffle_buffer: 64             # clips in each worker's shuffle buffer
