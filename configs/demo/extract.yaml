# `foresight demo` stage 6, on top of configs/extract/cpu_small.yaml (what differs for the demo):
#   foresight extract --config configs/extract/cpu_small.yaml --config configs/demo/extract.yaml \
#       --data.init_args.shards OUT/rollouts --model.init_args.predictor_checkpoint OUT/predictor/checkpoints/best.ckpt \
#       --trainer.callbacks.init_args.out_dir OUT/features
trainer:
  enable_progress_bar: true        # episodes/s while it runs
data:
  init_args:
    num_workers: 0                 # decode in the main process: on 2 cores a worker only competes with the model
model:
  init_args:
    pixel_size: 8                  # the 8 x 8 pooled frame ... (as cpu_small; the demo's z + pixels rows scored lower on its mixed set, so it has none)
    edge_grid: 8                   # ... and its colour edges, for the demo's binned_linear/pixels+edges row (as cpu_small)
