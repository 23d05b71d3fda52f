# AC predictor for BEHAVIOR-1K (paper, appendix "Action-conditioned predictor training").
# Frozen V-JEPA 2 ViT-g encoder + 24-layer, 1024-wide AC predictor trained from scratch; teacher-forcing L1 +
# 2-step rollout L1. Two H200s with an effective batch of 512 (256 per GPU), peak LR 2e-4 warmed up from 2.5e-5
# over 10 epochs, cosine to 0 at epoch 200, AdamW (0.9, 0.999), weight decay 0.04.
# Revised pi0.5 on the R1Pro robot: 23-D actions, chunks of 30 (20 sim steps executed per call).
#   foresight fit --config configs/predictor/behavior1k.yaml --data.shards DIR [--data.round R]
# Rollouts average 427 calls, so the encoder cost dominates: cache the tokens first (docs/predictor.md).
base: paper_base.yaml              # the shared recipe; the keys below override it (docs/predictor.md)
trainer:                           # overrides of the base, key by key (lists such as callbacks are replaced)
  default_root_dir: runs/predictor/behavior1k   # where logs and checkpoints go
  logger:                          # the base's CSVLogger
    init_args:                     # its arguments
      save_dir: runs/predictor/behavior1k   # the logger's directory
model:                             # the base's ACPredictorModule
  init_args:                       # its arguments
    backbone:                      # the base's V-JEPA 2 backbone
      init_args:                   # its arguments
        action_dim: 23             # R1Pro actions (checked against the shards' index.json)
        chunk_len: 30              # actions per chunk (checked against the shards' index.json)
data:                              # the base's RolloutDataModule
  init_args:                       # its arguments
    shards: data/behavior1k/rollouts   # rollout shards (index.json + *.tar); override with --data.shards
