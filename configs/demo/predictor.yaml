# `foresight demo` stage 5, on top of configs/predictor/cpu_small.yaml (what differs for the demo):
#   foresight fit --config configs/predictor/cpu_small.yaml --config configs/demo/predictor.yaml \
#       --data.init_args.shards OUT/pretrain --trainer.default_root_dir OUT/predictor \
#       --trainer.logger.init_args.save_dir OUT/predictor --trainer.callbacks.init_args.dirpath OUT/predictor/checkpoints
# The predictor trains on separately generated rollouts (seed + 1), never on the evaluation episodes.
trainer:
  max_epochs: 4                    # passes over the predictor's clips (cpu_small: 20; the demo's time budget)
  enable_progress_bar: true        # the demo shows progress
data:
  init_args:
    round: 0                       # the pretrain split has 10 folds: round 0 leaves only its 10 % test fold unused
