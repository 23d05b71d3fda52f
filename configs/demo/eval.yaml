# `foresight demo` stage 7, on top of configs/eval/tiny.yaml (what differs for the demo):
#   foresight evaluate --config configs/eval/tiny.yaml --config configs/demo/eval.yaml \
#       --features OUT/features --splits OUT/rollouts/splits.json --rollouts OUT/rollouts --output_dir OUT/eval
# Six methods x 3 folds = 18 detector fits within about 4 minutes on 2 CPU cores: the heads keep the paper's
# structure (2 layers, pre-norm causal Transformer with 4 heads, LSTM, MLP) at width 64 instead of 256.
methods:
  - {head: mlp, features: predicted, head_kwargs: {hidden_dim: 64}}
  - {head: lstm, features: predicted, head_kwargs: {hidden_dim: 64}}
  - {head: transformer, features: predicted, head_kwargs: {hidden_dim: 64, ff_dim: 256}}
  - {head: mlp, features: hidden, head_kwargs: {hidden_dim: 64}}
  - {head: lstm, features: hidden, head_kwargs: {hidden_dim: 64}}
  - {head: transformer, features: hidden, head_kwargs: {hidden_dim: 64, ff_dim: 256}}
detector:
  max_epochs: 20                   # epochs per fit; the best val/auroc epoch is kept
  batch_size: 16                   # episodes per batch (about 75 training episodes per fold)
  lr: 1.0e-3                       # Adam; larger than the paper's 1e-4 because 20 epochs replace its 300
figure_methods: [transformer/predicted]  # the paper's qualitative figure: Transformer on predicted latents
