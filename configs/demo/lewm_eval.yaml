# `foresight demo --stages lewm`: on top of configs/eval/lewm_cpu.yaml, only the rows the demo shows for LeWM.
methods:                           # binned_linear on LeWM's z_p and z_h (cpu_small's head and detector keys)
  - head: binned_linear
    features: predicted
    head_kwargs: {num_bins: 8}
    detector: {batch_size: 4096, weight_decay: 1.0e-4, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
  - head: binned_linear
    features: hidden
    head_kwargs: {num_bins: 8}
    detector: {batch_size: 4096, weight_decay: 1.0e-4, patience: 8, refit_on_val: true, cross_fit: 5, module_args: {optimizer: lbfgs, score_smoothing: 0.3}}
baselines:                         # LeWM's surprise (nothing trained), beside the heads
  - {name: surprise, features: predicted+hidden, args: {direction: both}}
figures: false                     # no figures for the extra row
