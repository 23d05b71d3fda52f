# foresight extract --config configs/extract/auto.yaml --data.init_args.shards DIR \
#     --model.init_args.predictor_checkpoint PRED.ckpt --trainer.callbacks.init_args.out_dir FEATURES_DIR
# Runs the frozen tiny V-JEPA 2 encoder + a trained tiny AC predictor over every episode of a rollout-shard
# set and writes feature shards (hidden z_h and predicted z_p per call). CPU demo / test scale.
# Dimensions are `auto`: read from the shards' index.json, as in configs/predictor/auto.yaml.
seed_everything: 0              # extraction is deterministic; the seed only fixes any random init
return_predictions: false       # records go to disk as they come, not into memory
model:
  class_path: foresight_pl.features.extraction.FeatureExtractor
  init_args:
    predictor_checkpoint: null  # ACPredictorModule checkpoint from `foresight fit` (null: untrained predictor)
    # The backbone below must match the one the checkpoint was trained with (configs/predictor/auto.yaml);
    # set `backbone: null` to rebuild it from the checkpoint's own hyper-parameters instead.
    backbone:
      class_path: foresight_pl.backbones.vjepa2.backbone.VJEPA2Backbone
      init_args:                # must match the backbone the predictor checkpoint was trained with
        preset: tiny            # encoder preset (64 px, 16 tokens per frame)
        predictor_preset: tiny  # AC predictor preset
        action_dim: auto        # A from index.json
        chunk_len: auto         # Hc from index.json
        action_token: flatten   # one Linear over the whole chunk (training from scratch)
        use_state: true         # a state token (as configs/predictor/auto.yaml)
        state_dim: auto         # S from index.json
        context_len: 4          # K: the predictor sees the last 4 calls
        img_size: auto          # the short side of index.json's image_size
data:
  class_path: foresight_pl.features.extraction.RolloutEpisodesDataModule
  init_args:
    shards: demo_output/rollouts  # rollout-shard directory (index.json + shards)
    splits_file: null             # optional splits.json to extract only some parts of one round
    round: null                   # that round (with splits_file)
    parts: null                   # those parts, e.g. [train, val, calib, test]; null = all
    num_workers: 0                # episode-decoding workers (0 = main process)
trainer:
  accelerator: cpu              # cpu | gpu | auto
  devices: 1                    # >1 with strategy ddp: ranks take disjoint episodes
  logger: false                 # nothing to log; features are the output
  enable_checkpointing: false   # predict writes no checkpoints
  callbacks:
    - class_path: foresight_pl.features.extraction.FeatureShardWriterCallback
      init_args:
        out_dir: demo_output/features  # feature directory (index.json + shards); re-runs skip finished episodes
        max_episodes_per_shard: 16     # episodes per shard; each finished shard survives an interruption
        skip_finished: true            # false: refuse a directory that already holds features
