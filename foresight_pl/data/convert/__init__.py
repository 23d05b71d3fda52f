"""Converters from robot data formats to rollout shards: `foresight data convert npz|lerobot|hdf5 SRC OUT`.

npz.py (one .npz file per episode), lerobot.py (LeRobot v2.1 / v3.0), hdf5.py (robomimic / LIBERO HDF5);
common.py holds what the robot formats share (call frames, labels, action modes); cli.py their options.
"""
