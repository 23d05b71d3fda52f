# Tiny random Cosmos-Predict2.5 AC backbone (42k-parameter DiT + 14k-parameter Wan VAE) trained with LoRA
# on the synthetic rollouts of `foresight data synth` (4-D actions, chunks of 8, 64x64 frames). CPU scale:
# every code path of the 2B model, no accuracy. From the repository root:
#   foresight fit --config plugins/foresight-cosmos/configs/tiny.yaml --data.init_args.shards DIR
seed_everything: 0                 # fixes the random tiny DiT, VAE and adapters (same on every rank)
trainer:
  accelerator: cpu                 # the tiny model is meant for CPUs
  devices: 1                       # processes
  precision: 32-true               # bf16-mixed is the choice for the 2B model on a GPU
  max_epochs: 2                    # passes over the training clips
  gradient_clip_val: 1.0           # clip the global gradient norm at 1 (the official recipe clips too)
  log_every_n_steps: 5             # how often step losses and the LR are written
  num_sanity_val_steps: 0          # no sanity validation pass
  enable_progress_bar: false       # quiet logs
  enable_model_summary: false      # no parameter table at start-up
  default_root_dir: runs/cosmos_tiny   # where logs go
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger   # metrics.csv under save_dir/name/version_N
    init_args:
      save_dir: runs/cosmos_tiny   # the logger's directory
      name: logs                   # metrics in save_dir/logs/version_N/metrics.csv
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/cosmos_tiny/checkpoints   # best.ckpt and last.ckpt
        monitor: val/loss          # keep the checkpoint with the lowest held-out flow-matching loss
        mode: min                  # lower is better
        save_top_k: 1              # one best checkpoint
        save_last: true            # and last.ckpt for --ckpt_path resume
        filename: best             # best.ckpt
        enable_version_counter: false   # overwrite best.ckpt of an earlier run
model:
  class_path: foresight_pl.predictor.module.ACPredictorModule
  init_args:
    backbone:
      class_path: cosmos_ac        # the plugin's entry-point name (foresight_cosmos.backbone.CosmosACBackbone)
      init_args:
        preset: tiny               # DiT: 2 blocks, width 32, 2 heads, cross-attention to a 32-wide context
        vae_preset: tiny           # VAE: diffusers' test size (base_dim 3), 16 latent channels, 8x / 4x strides
        variant: chunk             # one action embedding per future latent frame (the released layout)
        action_dim: 4              # synthetic actions (dx, dy, dz, gripper); checked against index.json
        chunk_len: 8               # actions per chunk; checked against index.json
        actions_per_latent: 4      # 8 actions -> 2 future latent frames (3 latent frames per clip)
        action_scale: 1.0          # synthetic actions are already O(1) (the release wants 20 x deltas)
        image_size: [64, 64]       # frames stay 64x64 -> 8x8 latent positions (64 tokens of 16 channels)
        solver: euler              # sampler for predict (extraction); unipc = official, x0 = one DiT call
        num_steps: 10              # Euler steps
        shift: 5.0                 # flow-schedule shift (official)
        seed: 0                    # the fixed noise of predict (online == offline)
        finetune: lora             # train LoRA adapters; the DiT stays frozen
        lora_rank: 4               # adapter rank (the official LoRA uses 32 on the 2B model)
        lora_alpha: 4.0            # adapter scale alpha / rank = 1
        train_action_mlps: true    # random action MLPs must learn too (with the released weights: false)
        context_file: null         # no Reason1 context: zero embedding (see the plugin README)
        checkpoint: null           # no official DiT file: random weights fixed by seed_everything
        context_len: 1             # the DiT conditions on the current frame only
    rollout_steps: 1               # only used by the copy-last reference logged next to val/loss
    lr: 1.0e-3                     # peak learning rate (LoRA on a tiny model)
    start_lr: 1.0e-4               # learning rate at step 0
    final_lr: 0.0                  # cosine annealing to 0
    warmup_epochs: 0.25            # a quarter of the first epoch
    weight_decay: 0.0              # no decay on adapters
    save_encoder: true             # keep the random VAE in checkpoints: there is no file to rebuild it from
data:
  class_path: foresight_pl.predictor.datamodule.RolloutDataModule
  init_args:
    shards: data/demo/rollouts     # rollout shards; override with --data.init_args.shards
    clip_len: 4                    # consecutive calls per clip: 3 (frame, chunk, next frame) training pairs
    stride: null                   # non-overlapping windows
    batch_size: 8                  # clips per process
    num_workers: 0                 # decode in the training process (tiny data)
    round: 0                       # cross-validation round: fold 0 is never read
    train_parts: [train, calib]    # all non-test episodes but the held-out ones
    val_parts: [val]               # held-out episodes for val/loss
    short_episodes: skip           # leave out episodes shorter than clip_len
    shuffle_buffer: 64             # clips in the shuffle buffer
