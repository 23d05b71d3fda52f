# AC predictor for the real ReactorX-200 rollouts (paper, appendix "Action-conditioned predictor training").
# Frozen V-JEPA 2 ViT-g encoder + 24-layer, 1024-wide AC predictor trained from scratch; teacher-forcing L1 +
# 2-step rollout L1. Two H200s with an effective batch of 32 (16 per GPU), peak LR 5e-5 warmed up from 5e-6
# over 10 epochs, cosine to 0 at epoch 200, AdamW (0.9, 0.999), weight decay 0.04.
# ACT / pi0.5 / SmolVLA on the ReactorX arm: 7-D actions; 12-14 calls per episode.
# chunk_len is the policy's chunk: ACT predicts 100 actions per call (the default below); for pi0.5 and
# SmolVLA (50-action chunks) pass --model.init_args.backbone.init_args.chunk_len=50. A wrong value stops
# the run before training with a ConfigError naming both numbers.
#   foresight fit --config configs/predictor/real_reactorx.yaml --data.shards DIR [--data.round R]
base: paper_base.yaml              # the shared recipe; the keys below override it (docs/predictor.md)
trainer:                           # overrides of the base, key by key (lists such as callbacks are replaced)
  default_root_dir: runs/predictor/real_reactorx   # where logs and checkpoints go
  logger:                          # the base's CSVLogger
    init_args:                     # its arguments
      save_dir: runs/predictor/real_reactorx   # the logger's directory
model:                             # the base's ACPredictorModule
  init_args:                       # its arguments
    backbone:                      # the base's V-JEPA 2 backbone
      init_args:                   # its arguments
        action_dim: 7              # ReactorX joint/gripper actions (checked against the shards' index.json)
        chunk_len: 100             # ACT actions per chunk (checked against the shards' index.json)
        activation_checkpointing: false  # batch 16 per GPU fits without recomputation
    lr: 5.0e-5                     # peak learning rate (paper, real robots)
    start_lr: 5.0e-6               # learning rate at step 0 (linear warm-up to lr)
data:                              # the base's RolloutDataModule
  init_args:                       # its arguments
    shards: data/real_reactorx/rollouts   # rollout shards (index.json + *.tar); override with --data.shards
    batch_size: 16                 # clips per GPU: 2 x 16 = the paper's effective batch of 32
    num_workers: 4                 # decode + preprocess workers per GPU
    shuffle_buffer: 256            # clips in each worker's shuffle buffer (the data sets are small)
