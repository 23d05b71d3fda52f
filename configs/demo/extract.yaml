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
    pixel_size: null               # no pooled-pixel kind: the demo's methods read z only (z + pixels scored lower on its mixed set)
