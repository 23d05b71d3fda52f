# foresight extract --config configs/extract/vjepa2_vitg.yaml --data.init_args.shards DIR \
#     --model.init_args.predictor_checkpoint PRED.ckpt --trainer.callbacks.init_args.out_dir FEATURES_DIR
# The paper's setting: the frozen V-JEPA 2 ViT-g encoder (official vitg.pt) and the AC predictor trained
# by `foresight fit --config configs/predictor/libero_long.yaml`, on GPUs with DDP (ranks take disjoint episodes).
seed_everything: 0              # extraction is deterministic; the seed only fixes any random init
return_predictions: false       # records go to disk as they come
model:                          # the LightningModule whose predict_step returns one episode's features
  class_path: foresight_pl.features.extraction.FeatureExtractor
  init_args:                    # FeatureExtractor arguments
    predictor_checkpoint: null  # path of the trained ACPredictorModule checkpoint (required in practice)
    backbone:                   # the world model; null rebuilds it from the checkpoint's hyper-parameters
      class_path: foresight_pl.backbones.vjepa2.backbone.VJEPA2Backbone
      init_args:                # must match configs/predictor/<benchmark>.yaml
        preset: vit_giant       # 1408 wide, 40 layers, 256 px
        predictor_preset: ac_vitg  # 24 blocks x 16 heads x 1024
        checkpoint: checkpoints/vitg.pt  # official encoder weights (downloaded by the user beforehand)
        checkpoint_key: target_encoder   # EMA weights
        action_dim: 7           # LIBERO-Long: 7-D end-effector delta actions
        chunk_len: 10           # pi0-FAST chunk length on LIBERO
        action_token: flatten   # Linear over the chunk (predictor trained from scratch)
        use_state: false        # no proprioceptive token
        context_len: 8          # K = 8 calls of context
        encode_batch_frames: 32 # frames encoded at once (bounds GPU memory)
data:                           # streams whole episodes of a rollout-shard set, disjoint per rank
  class_path: foresight_pl.features.extraction.RolloutEpisodesDataModule
  init_args:                    # RolloutEpisodesDataModule arguments
    shards: data/libero_long/rollouts  # rollout shards from `foresight data convert`
    splits_file: null           # extract everything (the evaluation selects parts later)
    round: null                 # that round of splits_file (with splits_file)
    parts: null                 # those parts, e.g. [train, val, calib, test]; null = all
    num_workers: 4              # decode episodes in 4 workers per rank
trainer:                        # Lightning Trainer arguments (predict loop only)
  accelerator: gpu              # cpu | gpu | auto
  devices: -1                   # every visible GPU; ranks take disjoint episodes
  strategy: ddp                 # ranks take disjoint episodes; parts merge into one index at the end
  precision: bf16-mixed         # encoder and predictor under bf16 autocast
  logger: false                 # nothing to log; features are the output
  enable_checkpointing: false   # predict writes no checkpoints
  callbacks:                    # the writer: feature shards + index.json, one part per rank, merged at the end
    - class_path: foresight_pl.features.extraction.FeatureShardWriterCallback
      init_args:                # FeatureShardWriterCallback arguments
        out_dir: data/libero_long/features  # feature directory
        max_episodes_per_shard: 64  # episodes per shard; each finished shard survives an interruption
        skip_finished: true     # resume: episodes already in out_dir are not extracted again
