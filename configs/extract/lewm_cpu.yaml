# foresight extract --config configs/extract/lewm_cpu.yaml --data.init_args.shards DIR \
#     --model.init_args.predictor_checkpoint runs/predictor_lewm_cpu/checkpoints/best.ckpt \
#     --trainer.callbacks.init_args.out_dir FEATURES_DIR
# LeWM features (docs/backbones.md): the backbone, encoder included, is rebuilt from the checkpoint of
# configs/predictor/lewm_cpu.yaml (backbone: null) in eval mode (BatchNorm running statistics), so z_h / z_p
# are the projected CLS embedding of each call and the predictor's next embedding, D = the preset's width.
seed_everything: 0              # extraction is deterministic; the seed only fixes any random init
return_predictions: false       # records go to disk as they come, not into memory
model:
  class_path: foresight_pl.features.extraction.FeatureExtractor
  init_args:
    predictor_checkpoint: null  # REQUIRED: the `foresight fit` checkpoint of configs/predictor/lewm_cpu.yaml
    backbone: null              # rebuilt from that checkpoint's hyper-parameters, with its trained weights
    pool_grid: null             # LeWM has one token per frame (the CLS embedding): nothing to pool
    pixel_size: 8               # also write `pixels` (frames average-pooled to 8 x 8 RGB, 192 values) for pixels / hidden+pixels heads (docs/results.md#frame-kinds-pixels-and-edges: 8 beat 16 alone); null: z only
    edge_grid: 8                # also write `edges` (each frame's colour structure tensor averaged over 8 x 8 cells, 384 values) for edges / pixels+edges heads (docs/results.md#frame-kinds-pixels-and-edges); null: none
data:
  class_path: foresight_pl.features.extraction.RolloutEpisodesDataModule
  init_args:
    shards: demo_output/rollouts  # rollout-shard directory (index.json + shards)
    splits_file: null             # optional splits.json to extract only some parts of one round
    round: null                   # that round (with splits_file)
    parts: null                   # those parts, e.g. [train, val, calib, test]; null = all
    num_workers: 0                # episode-decoding workers (0 = main process: fastest on a small CPU)
trainer:
  accelerator: cpu              # cpu | gpu | auto
  devices: 1                    # >1 with strategy ddp: ranks take disjoint episodes
  logger: false                 # nothing to log; features are the output
  enable_checkpointing: false   # predict writes no checkpoints
  enable_progress_bar: false    # quiet logs
  callbacks:
    - class_path: foresight_pl.features.extraction.FeatureShardWriterCallback
      init_args:
        out_dir: demo_output/features  # feature directory (index.json + shards); re-runs skip finished episodes
        max_episodes_per_shard: 16     # episodes per shard; each finished shard survives an interruption
        skip_finished: true            # false: refuse a directory that already holds features
