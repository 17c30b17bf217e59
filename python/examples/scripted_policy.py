"""The scripted oracle from Python: turn the shoulder until the hand is at the glass, then close.

It reads privileged state (where the glass is), which a learning agent never sees; it shows the
task is solvable and how the action space works: a_shoulder in [-1, 1] turns the shoulder by that
fraction of the scene's arm.max_step_deg (20 degrees in nico_grasp), a_hand > 0 closes the hand
and runs the grasp check. Saves the first environment's first episode as frames.npy.

    python python/examples/scripted_policy.py
"""

import tomllib  # Python >= 3.11

import numpy as np

from lagrasp import GraspVectorEnv

CLOSE_WITHIN_DEG = 1.0  # lagrasp::policy::SCRIPTED_CLOSE_TOLERANCE_DEG

env = GraspVectorEnv(8, seed=1, device="cpu")
MAX_STEP_DEG = tomllib.loads(env.scene_toml)["arm"]["max_step_deg"]
obs, _ = env.reset()
frames, episodes, successes = [obs[0]], 0, 0
while episodes < 64:
    p = env.privileged()
    err = p["glass_deg"] - p["shoulder_deg"]
    close = np.abs(err) < CLOSE_WITHIN_DEG
    actions = np.stack(
        [np.where(close, 0.0, np.clip(err / MAX_STEP_DEG, -1, 1)), np.where(close, 1.0, -1.0)],
        axis=1,
    ).astype(np.float32)
    obs, reward, terminated, truncated, info = env.step(actions)
    if episodes == 0:
        frames.append(info["final_obs"][0] if terminated[0] or truncated[0] else obs[0])
    episodes += int((terminated | truncated).sum())
    successes += int(info["success"].sum())
print(f"scripted oracle: {successes} grasps in {episodes} episodes")
np.save("frames.npy", np.stack(frames))
