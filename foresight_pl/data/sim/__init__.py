"""PyBullet Franka Panda rollouts (optional extra `foresight-pl[sim]`): long-horizon tasks, real physics.

`foresight data sim --task stack|bins|upright ...` writes rollout shards; see docs/data.md §8.
"""
