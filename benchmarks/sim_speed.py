"""Where the time of a simulated episode goes: rendering (full vs low-poly Panda), physics, reset, one episode.

python benchmarks/sim_speed.py [--size 64] [--repeats 30]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from foresight_pl.data.sim.engine import World
from foresight_pl.data.sim.perturb import Levels
from foresight_pl.data.sim.rollout import SimConfig, simulate_episode


def _per_call(fn, repeats: int) -> float:
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def main() -> None:
    """Print milliseconds per operation, side by side."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    w = World(args.size)
    low = w.urdf
    rows = []
    for name, urdf in (("full meshes (pybullet_data panda.urdf)", "franka_panda/panda.urdf"), ("low-poly (ours)", low)):
        w.urdf = urdf
        reset = _per_call(w.reset, 5)
        render = _per_call(w.render, args.repeats)
        rows.append((name, reset, render))
    w.urdf = low
    w.reset()
    act = np.array((0.0, 0.0, 0.0, -1.0))
    step = _per_call(lambda: w.act(act), args.repeats * 4)
    print(f"{'Panda visuals':<40} {'reset (ms)':>10} {'render (ms)':>12}")
    for name, reset, render in rows:
        print(f"{name:<40} {reset * 1e3:>10.1f} {render * 1e3:>12.1f}")
    print(f"render ratio full / low-poly: {rows[0][2] / rows[1][2]:.1f}x")
    print(f"one action, arm at rest (8 physics steps, 50 solver iterations, IK): {step * 1e3:.2f} ms")
    for task in ("stack", "bins", "upright"):
        for prob, what in ((0.0, "unperturbed"), (1.0, "perturbed")):
            cfg = SimConfig(task=task, size=args.size, levels=Levels(prob=prob)).check()
            r = simulate_episode(w, cfg, seed=0, index=0)
            e = r.episode
            print(
                f"{task:<8} {what:<12} {e.num_calls:>3} calls, label {e.label}, "
                f"{r.counterfactuals} counterfactuals: {r.seconds:.2f} s"
            )


if __name__ == "__main__":
    main()
