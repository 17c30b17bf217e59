"""Uniform random actions in 16 grasp worlds; prints what the episodes ended in.

    python python/examples/random_policy.py
"""

import numpy as np

from lagrasp import GraspVectorEnv

env = GraspVectorEnv(16, seed=0, device="cpu")
obs, info = env.reset(seed=0)
ended = {"success": 0, "toppled": 0, "time limit": 0}
for t in range(500):
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    ended["success"] += int(info["success"].sum())
    ended["toppled"] += int(info["toppled"].sum())
    ended["time limit"] += int(truncated.sum())
print(f"{sum(ended.values())} episodes: {ended}; last frames {obs.shape} {obs.dtype}")
