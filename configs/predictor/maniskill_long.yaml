# AC predictor for ManiSkill-Long (paper, appendix "Action-conditioned predictor training").
# Frozen V-JEPA 2 ViT-g encoder + 24-layer, 1024-wide AC predictor trained from scratch; teacher-forcing L1 +
# 2-step rollout L1. Two H200s with an effective batch of 512 (256 per GPU), peak LR 2e-4 warmed up from 2.5e-5
# over 10 epochs, cosine to 0 at epoch 200, AdamW (0.9, 0.999), weight decay 0.04.
# pi0-FAST on ManiSkill: 8-D actions, chunks of 16.
#   foresight fit --config configs/predictor/maniskill_long.yaml --data.shards DIR [--data.round R]
# With little GPU memory, cache the encoder tokens first (docs/predictor.md, "Token cache").
base: paper_base.yaml              # the shared recipe; the keys below override it (docs/predictor.md)
trainer:                           # overrides of the base, key by key (lists such as callbacks are replaced)
  default_root_dir: runs/predictor/maniskill_long   # where logs and checkpoints go
  logger:                          # the base's CSVLogger
    init_args:                     # its arguments
      save_dir: runs/predictor/maniskill_long   # the logger's directory
model:                             # the base's ACPredictorModule
  init_args:                       # its arguments
    backbone:                      # the base's V-JEPA 2 backbone
      init_args:                   # its arguments
        action_dim: 8              # pi0-FAST ManiSkill actions (checked against the shards' index.json)
        chunk_len: 16              # actions per chunk (checked against the shards' index.json)
data:                              # the base's RolloutDataModule
  init_args:                       # its arguments
    shards: data/maniskill_long/rollouts   # rollout shards (index.json + *.tar); override with --data.shards
