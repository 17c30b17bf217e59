"""lagrasp's grasp world as a Gymnasium ``VectorEnv``.

A camera sees a robot arm (a shoulder joint and a hand that opens and closes) and a glass on a
table; the observation is its 64x32 RGB frame, channel-major (``(3, 32, 64)`` uint8). An action is
``(a_shoulder, a_hand)`` in ``[-1, 1]^2``: the shoulder turns by ``a_shoulder`` times the scene's
``arm.max_step_deg``; ``a_hand > 0`` closes the hand, which ends in a grasp check. The reward is
+10 for a grasp (the fingers hold the glass through the check rotation in rapier3d's physics),
-10 for a toppled glass, 0 otherwise; an episode lasts at most T = 50 steps.

The physics, rendering and auto-reset run in Rust (``lagrasp._native``, the library's
``vector_env::PixelVecEnv``), with the GIL released; this module adds the spaces and the info
dicts. For a seed, the observations, rewards and flags equal those of ``lagrasp rollout`` bit for
bit (``tests/test_vector_env.py``).

Auto-reset is ``AutoresetMode.SAME_STEP``: an environment whose episode ends (terminated: a
grasp or a topple; truncated: T steps) starts its next episode in the same ``step``; the
observation returned is the new episode's first, and the frame it ended in is in
``info["final_obs"][i]`` (with ``info["final_info"]``). It is what the Rust trainer does, so the
two see the same episodes, and no step is spent on a reset.
"""

from __future__ import annotations

import os
from typing import Any, Optional, Union

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _native

__all__ = ["GraspVectorEnv", "embedded_scenes", "OBS_SHAPE"]

#: One observation: channel-major RGB, row 0 at the top.
OBS_SHAPE = tuple(_native.FRAME_SHAPE)

_DEVICES = ("auto", "cpu", "gpu")


def embedded_scenes() -> list[str]:
    """The scene names ``scene=`` accepts besides a file path."""
    return list(_native.embedded_scenes())


def _check_int(name: str, value: Any, minimum: int, below: Optional[int] = None) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an int, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be at least {minimum}, got {value}")
    if below is not None and value >= below:
        raise ValueError(f"{name} must be below {below}, got {value}")
    return int(value)


def _check_seed(seed: Any) -> Optional[int]:
    """None, or one master seed in [0, 2**64) (each environment's seed derives from it)."""
    return None if seed is None else _check_int("seed", seed, 0, 2**64)


class GraspVectorEnv(VectorEnv):
    """``num_envs`` grasp worlds stepped in lockstep in Rust.

    Args:
        num_envs: environments (at least 1).
        scene: a scene file (TOML, as ``lagrasp --scene`` takes), or the name of an embedded
            scene (:func:`embedded_scenes`); ``None`` is the embedded ``nico_grasp``.
        seed: master seed of the first episodes (``reset(seed=...)`` replaces it).
        device: where frames are rendered: ``"cpu"``, ``"gpu"`` (a wgpu adapter, required), or
            ``"auto"`` (a hardware GPU if there is one, else the CPU). Physics is on the CPU.
        threads: threads of the physics (and CPU rendering) pool; 0 = all cores.
        allow_software_adapter: let ``device="gpu"`` use a software adapter (lavapipe).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int,
        scene: Union[str, os.PathLike, None] = None,
        seed: int = 0,
        device: str = "auto",
        threads: int = 0,
        allow_software_adapter: bool = False,
    ):
        num_envs = _check_int("num_envs", num_envs, 1)
        threads = _check_int("threads", threads, 0)
        seed = _check_seed(seed) or 0
        if not isinstance(device, str) or device.lower() not in _DEVICES:
            raise ValueError(f"device must be one of {', '.join(_DEVICES)}; got {device!r}")
        if scene is not None and not isinstance(scene, (str, os.PathLike)):
            raise ValueError(f"scene must be a path, an embedded scene's name or None; got {scene!r}")
        self._env = _native.NativeVecEnv(
            num_envs,
            None if scene is None else os.fspath(scene),
            seed,
            device.lower(),
            threads,
            bool(allow_software_adapter),
        )
        self.num_envs = num_envs
        self.single_observation_space = spaces.Box(0, 255, OBS_SHAPE, np.uint8)
        self.single_action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = None

    # -- what the Rust side knows -----------------------------------------------------------

    @property
    def device(self) -> str:
        """``cpu``, or ``gpu (<adapter>, <backend>)``."""
        return self._env.device

    @property
    def threads(self) -> int:
        return self._env.threads

    @property
    def max_steps(self) -> int:
        """T, the episode length of the scene."""
        return self._env.max_steps

    @property
    def scene_toml(self) -> str:
        """The scene as TOML (save it to run ``lagrasp`` on the same world)."""
        return self._env.scene_toml

    def privileged(self) -> dict[str, np.ndarray]:
        """Where the glass is, per environment (for scripted baselines and debugging; the
        paper's agent never sees it): ``shoulder_deg``, ``shoulder_target_deg``, ``glass_deg``
        (the shoulder angle that puts the hand centre at the glass), ``glass_tilt_deg``, and
        ``glass`` and ``hand_centre`` positions ``(N, 3)`` in metres."""
        return self._env.privileged()

    def scripted_actions(self) -> np.ndarray:
        """The scripted oracle's actions ``(N, 2)``: turn to the glass, then close the hand."""
        return self._env.scripted_actions()

    # -- the VectorEnv API ------------------------------------------------------------------

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        """New episodes in every environment; ``seed`` replaces the master seed, so the episodes
        that follow are those of ``GraspVectorEnv(num_envs, seed=seed)``. Without it each world
        draws its next glass placement from its own stream (a new env's first ``reset()`` keeps
        the episodes it was built with). ``options`` is accepted and must be empty or None."""
        seed = _check_seed(seed)
        if options:
            raise ValueError(f"GraspVectorEnv.reset takes no options, got {options!r}")
        super().reset(seed=seed)
        obs = self._env.reset(seed)
        return obs, {}

    def step(self, actions):
        """Steps every environment with ``actions`` ``(num_envs, 2)`` (any float dtype; values
        outside [-1, 1] are clipped as in training). Returns ``(obs, reward, terminated,
        truncated, info)``: ``info["success"]``, ``info["toppled"]`` per environment, and, where
        an episode ended, ``info["final_obs"]`` and ``info["final_info"]`` (SAME_STEP)."""
        a = np.asarray(actions)
        if a.dtype.kind != "f":
            raise ValueError(
                f"actions must be a float array (float32 is native), got dtype {a.dtype}"
            )
        if a.shape != (self.num_envs, 2):
            raise ValueError(
                f"actions must have shape ({self.num_envs}, 2), one (a_shoulder, a_hand) per "
                f"environment; got {a.shape}"
            )
        if not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
            raise ValueError(
                f"actions must be finite; environment(s) {bad.tolist()} got "
                f"{a[bad].tolist()}"
            )
        a = np.ascontiguousarray(a, dtype=np.float32)
        obs, reward, terminated, truncated, success, toppled, final_obs = self._env.step(a)
        every = np.ones(self.num_envs, dtype=np.bool_)
        info: dict[str, Any] = {
            "success": success,
            "_success": every,
            "toppled": toppled,
            "_toppled": every.copy(),
        }
        if final_obs is not None:
            ended = terminated | truncated
            objs = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(ended):
                objs[i] = final_obs[i]
            info["final_obs"], info["_final_obs"] = objs, ended
            info["final_info"] = {
                "success": success & ended,
                "_success": ended.copy(),
                "toppled": toppled & ended,
                "_toppled": ended.copy(),
            }
            info["_final_info"] = ended.copy()
        return obs, reward, terminated, truncated, info

    def close_extras(self, **kwargs):
        self._env = None

    def __repr__(self) -> str:
        where = self._env.device if self._env is not None else "closed"
        return f"GraspVectorEnv(num_envs={self.num_envs}, device={where!r})"
