# AC predictor for LIBERO-Long (paper, appendix "Action-conditioned predictor training").
# Frozen V-JEPA 2 ViT-g encoder + 24-layer, 1024-wide, frame-causal AC predictor trained from scratch;
# loss = teacher-forcing L1 + 2-step rollout L1. One H200, batch 256, peak LR 2e-4 warmed up from 2.5e-5
# over 10 epochs, cosine to 0 at epoch 200, AdamW (0.9, 0.999), weight decay 0.04.
# pi0-FAST on LIBERO: 7-D actions, chunks of 10 (5 executed per call).
#   foresight fit --config configs/predictor/libero_long.yaml --data.shards DIR [--data.round R]
# With little GPU memory, cache the encoder tokens first (docs/predictor.md, "Token cache").
base: paper_base.yaml              # the shared recipe; the keys below override it (docs/predictor.md)
trainer:                           # overrides of the base, key by key (lists such as callbacks are replaced)
  devices: 1                       # the paper trains LIBERO on a single GPU
  strategy: auto                   # "ddp" for several GPUs (the batch below is per GPU)
  default_root_dir: runs/predictor/libero_long   # where logs and checkpoints go
  logger:                          # the base's CSVLogger
    init_args:                     # its arguments
      save_dir: runs/predictor/libero_long   # the logger's directory
model:                             # the base's ACPredictorModule
  init_args:                       # its arguments
    backbone:                      # the base's V-JEPA 2 backbone
      init_args:                   # its arguments
        action_dim: 7              # pi0-FAST LIBERO actions (checked against the shards' index.json)
        chunk_len: 10              # actions per chunk (checked against the shards' index.json)
data:                              # the base's RolloutDataModule
  init_args:                       # its arguments
    shards: data/libero_long/rollouts   # rollout shards (index.json + *.tar); override with --data.shards
    batch_size: 256                # clips per GPU (paper: 256 on one GPU)
