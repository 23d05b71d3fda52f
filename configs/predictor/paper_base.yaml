# The paper's AC predictor recipe (appendix "Action-conditioned predictor training"), shared by the five
# benchmark configs beside it (libero_long, maniskill_long, behavior1k, real_franka, real_reactorx): each starts
# with `base: paper_base.yaml` and overrides only what differs (GPUs, action shapes, LR, batch, paths).
# Frozen V-JEPA 2 ViT-g encoder + 24-layer, 1024-wide, frame-causal AC predictor trained from scratch;
# loss = teacher-forcing L1 + 2-step rollout L1; linear warm-up over 10 epochs, cosine to 0 at epoch 200,
# AdamW (0.9, 0.999), weight decay 0.04. Not meant to run alone (BENCHMARK stands for a benchmark's name).
seed_everything: 0                 # same predictor init on every rank and every run
trainer:
  accelerator: gpu                 # cuda; "cpu" works but a ViT-g encoder is far too slow there
  devices: 2                       # the paper uses 2 GPUs everywhere but LIBERO (1)
  strategy: ddp                    # one process per GPU; shards are split by rank (the batch below is per GPU)
  precision: bf16-mixed            # bf16 autocast with fp32 weights, as V-JEPA 2-AC trains
  max_epochs: 200                  # paper: 200 epochs in total (the cosine reaches 0 at the last step)
  gradient_clip_val: 1.0           # clip the global gradient norm at 1 (V-JEPA 2 recipes clip near 1)
  log_every_n_steps: 10            # how often step losses and the LR are written
  check_val_every_n_epoch: 5       # held-out loss every 5 epochs
  num_sanity_val_steps: 1          # one validation batch before training catches data errors early
  default_root_dir: runs/predictor/BENCHMARK   # where logs and checkpoints go (each benchmark names its own)
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger   # metrics.csv under save_dir/name/version_N
    init_args:
      save_dir: runs/predictor/BENCHMARK   # the logger's directory (each benchmark names its own)
      name: logs                       # metrics in save_dir/logs/version_N/metrics.csv
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/loss          # keep the checkpoint with the lowest held-out loss ...
        mode: min                  # lower val/loss is better
        save_top_k: 1              # keep one best checkpoint
        save_last: true            # ... and last.ckpt, which --ckpt_path resumes from
        filename: best             # best.ckpt
model:
  class_path: foresight_pl.predictor.module.ACPredictorModule
  init_args:
    backbone:
      class_path: foresight_pl.backbones.vjepa2.backbone.VJEPA2Backbone
      init_args:
        preset: vit_giant          # ViT-g/16 encoder, 1408-D tokens, 256 per 256x256 frame (frozen)
        checkpoint: checkpoints/vjepa2-ac-vitg.pt   # encoder weights (its "encoder" key); paper's start point
        checkpoint_key: encoder    # what the hub loads
        predictor_preset: ac_vitg  # 24 layers, width 1024, 16 heads (305 M parameters with ViT-g)
        predictor_checkpoint: null # null: predictor trained from scratch, as in the paper
        action_dim: auto           # the policy's action width: each benchmark sets it (auto: from the shards' index.json)
        chunk_len: auto            # actions per chunk: each benchmark sets it (auto: from the shards' index.json)
        action_token: flatten      # one action token = Linear over the whole chunk_len x action_dim chunk
        use_state: false           # no proprioception token (the detector watches images + actions)
        context_len: 8             # window of 8 policy calls, as at extraction time
        img_size: 256              # frames are resized/cropped to 256x256
        activation_checkpointing: true   # recompute predictor blocks in backward: fits batch 256 per GPU
        encode_batch_frames: 512   # encode at most 512 frames at once (bounds encoder activation memory)
    rollout_steps: 2               # n of the autoregressive rollout loss
    lr: 2.0e-4                     # peak learning rate (simulation benchmarks)
    start_lr: 2.5e-5               # learning rate at step 0 (linear warm-up to lr)
    final_lr: 0.0                  # cosine annealing to 0
    warmup_epochs: 10              # paper: 10 warm-up epochs (converted to steps from the loader length)
    weight_decay: 0.04             # on weight matrices; biases and norms get none
    betas: [0.9, 0.999]            # AdamW betas
    eps: 1.0e-8                    # AdamW epsilon
    save_encoder: false            # checkpoints hold only the predictor (the encoder comes from `checkpoint`)
data:
  class_path: foresight_pl.predictor.datamodule.RolloutDataModule
  init_args:
    shards: data/BENCHMARK/rollouts   # rollout shards (index.json + *.tar): each benchmark names its own; --data.shards
    clip_len: 8                    # K consecutive policy calls per training clip
    stride: null                   # null = clip_len: non-overlapping windows (plus one clip ending at the last call)
    batch_size: 256                # clips per GPU: 2 x 256 = the paper's effective batch of 512 (simulation)
    num_workers: 8                 # decode + preprocess workers per GPU
    round: 0                       # cross-validation round: fold 0 is the test set and is never read
    train_parts: [train, calib]    # all non-test episodes but the held-out ones (DESIGN §3.3)
    val_parts: [val]               # held-out episodes for the validation loss, each clip once
    short_episodes: error          # an episode shorter than clip_len stops the run with its id ("skip" to leave it out)
    shuffle_buffer: 1024           # clips in each worker's shuffle buffer
