# foresight extract --config plugins/foresight-cosmos/configs/extract_tiny.yaml --data.init_args.shards DIR \
#     --model.init_args.predictor_checkpoint runs/cosmos_tiny/checkpoints/best.ckpt \
#     --trainer.callbacks.init_args.out_dir FEATURES_DIR
# z_h = pooled VAE latent of each frame, z_p = pooled sampled future latents under the chunk (16-D each).
seed_everything: 0              # extraction is deterministic (fixed sampler noise); the seed fixes random inits
return_predictions: false       # records go to disk as they come
model:
  class_path: foresight_pl.features.extraction.FeatureExtractor
  init_args:
    predictor_checkpoint: null  # `foresight fit` checkpoint of configs/tiny.yaml (null: untrained adapters)
    backbone: null              # null: rebuilt from the checkpoint's own hyper-parameters (class_path cosmos_ac)
data:
  class_path: foresight_pl.features.extraction.RolloutEpisodesDataModule
  init_args:
    shards: demo_output/rollouts  # rollout-shard directory
    splits_file: null             # optional splits.json to extract only some parts of one round
    round: null                   # that round (with splits_file)
    parts: null                   # those parts; null = all
    num_workers: 0                # episode-decoding workers
trainer:
  accelerator: cpu              # cpu | gpu | auto
  devices: 1                    # >1 with strategy ddp: ranks take disjoint episodes
  logger: false                 # features are the output
  enable_checkpointing: false   # predict writes no checkpoints
  callbacks:
    - class_path: foresight_pl.features.extraction.FeatureShardWriterCallback
      init_args:
        out_dir: demo_output/features_cosmos  # feature directory
        max_episodes_per_shard: 16            # episodes per shard
        skip_finished: true                   # re-runs skip finished episodes
