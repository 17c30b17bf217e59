"""Evaluating a policy on fixed glass placements, as the Rust trainer and ``lagrasp report`` do.

:func:`run_episodes` plays ``episodes`` episodes of ``policy`` in a :class:`~lagrasp.GraspVectorEnv`
seeded with one master seed, each of ``envs`` worlds keeping its first
``episodes // envs (+1 for the first episodes % envs)`` episodes: the quota of the library's
``eval::run_episodes_with``, so with :data:`HELD_OUT_SEED` and 8 worlds it plays the held-out
placements of every run's ``held_out.json`` (``src/report.rs``), and with :data:`EVAL_SEED` those
of the trainer's greedy evaluations (``eval.csv``, ``src/train.rs``). Nothing here needs a learning
library; ``python/baselines/train.py`` uses it for Stable-Baselines3's policies.
"""

from __future__ import annotations

from typing import Any, Callable, Optional

import numpy as np

from . import GraspVectorEnv

__all__ = [
    "EVAL_SEED",
    "HELD_OUT_EPISODES",
    "HELD_OUT_NOISE",
    "HELD_OUT_SEED",
    "PARKED_TOL_DEG",
    "run_episodes",
    "held_out",
]

#: Master seed of the held-out evaluation (``report::HELD_OUT_SEED``): no training run (seeds
#: 1..K, 101..105) and no greedy evaluation uses it.
HELD_OUT_SEED = 0x686F_6C64_6F75_7431
#: Episodes of the held-out evaluation (``report::HELD_OUT_EPISODES``, issue 18).
HELD_OUT_EPISODES = 200
#: sigma of the noisy held-out evaluation (``report::HELD_OUT_NOISE``: §V's exploration noise).
HELD_OUT_NOISE = 0.35
#: Master seed of the trainer's greedy evaluations (``train::EVAL_SEED``, ``eval.csv``).
EVAL_SEED = 0x6576_616C_7365_7431
#: An episode is parked when the shoulder stays within this many degrees of its start
#: (``report::PARKED_TOL_DEG``).
PARKED_TOL_DEG = 1.0

#: ``policy(obs, env) -> actions``: ``obs`` as ``env.step`` returns it, actions ``(N, 2)``.
Policy = Callable[[np.ndarray, GraspVectorEnv], np.ndarray]


def run_episodes(
    policy: Policy,
    episodes: int,
    *,
    seed: int,
    scene: Any = "nico_grasp_calibrated",
    envs: int = 8,
    obs_mode: str = "state",
    state_time: bool = True,
    sigma: float = 0.0,
    noise_seed: Optional[int] = None,
    threads: int = 1,
    device: str = "cpu",
    record: Optional[list] = None,
) -> dict[str, float]:
    """Plays ``episodes`` episodes of ``policy`` (Gaussian noise of ``sigma`` added to every
    action and clipped to [-1, 1], as ``lagrasp eval --noise``; its stream seeded by
    ``noise_seed``, else by ``seed``) and returns ``episodes``, ``success_rate``, ``topple_rate``,
    ``mean_return``, ``mean_steps`` and ``parked_rate`` (the share of episodes whose shoulder
    stayed within :data:`PARKED_TOL_DEG` of its angle at t = 0 in every state the policy acted
    in, ``Tracer::parked_share``). With a ``record`` list, one dict per kept episode is appended
    to it: ``env``, ``episode`` (its index in that world), ``glass_deg`` (the placement, at
    t = 0), ``steps``, ``ext_return``, ``success``, ``toppled``, ``parked`` (``lagrasp eval
    --trace`` writes the same episodes)."""
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    envs = max(1, min(envs, episodes))
    env = GraspVectorEnv(envs, scene=scene, seed=seed, device=device, threads=threads,
                         obs_mode=obs_mode, state_time=state_time)
    try:
        quota = np.array([episodes // envs + int(i < episodes % envs) for i in range(envs)])
        rng = np.random.default_rng(seed if noise_seed is None else noise_seed)
        obs, _ = env.reset()
        kept = np.zeros(envs, dtype=np.int64)
        ret = np.zeros(envs)
        steps = np.zeros(envs, dtype=np.int64)
        start = np.zeros(envs)
        glass = np.zeros(envs)
        moved = np.zeros(envs)
        rows: list[tuple[float, int, bool, bool, bool]] = []
        while (kept < quota).any():
            p = env.privileged()
            shoulder = p["shoulder_deg"].astype(np.float64)
            fresh = steps == 0
            start[fresh], moved[fresh] = shoulder[fresh], 0.0
            glass[fresh] = p["glass_deg"][fresh]
            moved = np.maximum(moved, np.abs(shoulder - start))
            a = np.asarray(policy(obs, env), dtype=np.float32).reshape(envs, 2)
            if sigma > 0:
                a = np.clip(a + sigma * rng.standard_normal(a.shape), -1.0, 1.0).astype(np.float32)
            obs, reward, term, trunc, info = env.step(a)
            ret += reward
            steps += 1
            for i in np.flatnonzero(term | trunc):
                if kept[i] < quota[i]:
                    rows.append((float(ret[i]), int(steps[i]), bool(info["success"][i]),
                                 bool(info["toppled"][i]), bool(moved[i] <= PARKED_TOL_DEG)))
                    if record is not None:
                        r = rows[-1]
                        record.append({"env": int(i), "episode": int(kept[i]),
                                       "glass_deg": float(glass[i]), "steps": r[1],
                                       "ext_return": r[0], "success": r[2], "toppled": r[3],
                                       "parked": r[4]})
                    kept[i] += 1
                ret[i], steps[i] = 0.0, 0
    finally:
        env.close()
    r = np.array([x[0] for x in rows])
    return {
        "episodes": len(rows),
        "success_rate": float(np.mean([x[2] for x in rows])),
        "topple_rate": float(np.mean([x[3] for x in rows])),
        "mean_return": float(r.mean()),
        "mean_steps": float(np.mean([x[1] for x in rows])),
        "parked_rate": float(np.mean([x[4] for x in rows])),
    }


def held_out(policy: Policy, episodes: int = HELD_OUT_EPISODES, **kwargs) -> dict[str, Any]:
    """The held-out evaluation of ``held_out.json`` (``report::held_out``): ``policy`` on
    ``episodes`` placements of :data:`HELD_OUT_SEED` in 8 worlds, then the same placements under
    noise of sigma :data:`HELD_OUT_NOISE` (``noisy``). The keys are the Rust file's (plus
    ``mean_steps``); the noise stream is numpy's, not the Rust one, so ``noisy`` is comparable in
    distribution only. ``kwargs`` go to :func:`run_episodes` (scene, obs_mode, state_time, ...)."""
    kwargs.setdefault("envs", 8)
    det = run_episodes(policy, episodes, seed=HELD_OUT_SEED, **kwargs)
    noisy = run_episodes(policy, episodes, seed=HELD_OUT_SEED, sigma=HELD_OUT_NOISE, **kwargs)
    return {
        "seed": HELD_OUT_SEED,
        "episodes": det["episodes"],
        "success_rate": det["success_rate"],
        "topple_rate": det["topple_rate"],
        "mean_return": det["mean_return"],
        "parked_rate": det["parked_rate"],
        "mean_steps": det["mean_steps"],
        "noisy": {
            "sigma": HELD_OUT_NOISE,
            "success_rate": noisy["success_rate"],
            "topple_rate": noisy["topple_rate"],
            "mean_return": noisy["mean_return"],
            "parked_rate": noisy["parked_rate"],
        },
    }
