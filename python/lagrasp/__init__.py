"""lagrasp's grasp world as a Gymnasium ``VectorEnv``.

A camera sees a robot arm (a shoulder joint and a hand that opens and closes) and a glass on a
table; the observation is its 64x32 RGB frame, channel-major (``(3, 32, 64)`` uint8), or with
``obs_mode="state"`` the world's true state (``(16,)`` float32, the trainer's
``observation = "state"``; layout below, :data:`STATE_LAYOUT`). An action is
``(a_shoulder, a_hand)`` in ``[-1, 1]^2``: the shoulder turns by ``a_shoulder`` times the scene's
``arm.max_step_deg``; ``a_hand > 0`` closes the hand, which ends in a grasp check. The reward is
+10 for a grasp (the fingers hold the glass through the check rotation in rapier3d's physics),
-10 for a toppled glass, 0 otherwise; an episode lasts at most T = 50 steps.

The physics, rendering and auto-reset run in Rust (``lagrasp._native``, the library's
``vector_env::PixelVecEnv``), with the GIL released; this module adds the spaces and the info
dicts. For a seed, the observations, rewards and flags equal those of ``lagrasp rollout`` bit for
bit (``lagrasp rollout --obs-mode state`` for the state mode; ``tests/test_vector_env.py``).

Auto-reset is ``AutoresetMode.SAME_STEP``: an environment whose episode ends (terminated: a
grasp or a topple; truncated: T steps) starts its next episode in the same ``step``; the
observation returned is the new episode's first, and the frame (or state) it ended in is in
``info["final_obs"][i]`` (with ``info["final_info"]``). It is what the Rust trainer does, so the
two see the same episodes, and no step is spent on a reset.

The state observation (``obs_mode="state"``; built by ``src/sim/state.rs``, whose module doc is
the reference for its layout and scaling), one float32 per entry:

== ========================================================= ================================
i  what                                                      scaling
== ========================================================= ================================
0  measured shoulder angle                                   0 at the scene's lower
                                                             ``arm.limits_deg``, 1 at the upper
1  the shoulder motor's target                               as 0
2  the glass's place on its arc (the shoulder angle that     as 0
   puts the hand at it)
3  the glass relative to the hand, (2) - (0)                 0.5 + 0.5 (glass - shoulder) / span
4  the glass's tilt from vertical                            tilt / ``task.topple_tilt_deg``
                                                             (1 = toppled)
5  the hand's closure (command)                              0 open, 1 closed
6  the glass's distance from the shoulder axis               distance / ``hand.reach``
7  time t / T (steps of the episode so far over T)           0 when ``state_time=False``
8+ unused (0)
== ========================================================= ================================

Every entry is finite and at least 0 (``state.rs`` clamps them below at 0 and replaces a
non-finite value by 0). Entries 5 and 7 are at most 1 (a closure is 0 or 1; t never exceeds T) and
8-15 are 0; the others are about unit range while the arm and glass stay in the scene's window,
but have no upper bound the physics guarantees (the glass can be pushed past its arc or reach,
tilted past the topple angle up to 180 degrees, the shoulder overshoots its limits a little), so
their upper bound in the observation space is ``inf``.
"""

from __future__ import annotations

import os
from typing import Any, Optional, Union

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _native

__all__ = ["GraspVectorEnv", "embedded_scenes", "state_space", "OBS_SHAPE", "STATE_SHAPE"]

#: One observation of ``obs_mode="rgb"``: channel-major RGB, row 0 at the top.
OBS_SHAPE = tuple(_native.FRAME_SHAPE)
#: One observation of ``obs_mode="state"``: the 16 entries of the module doc's table.
STATE_SHAPE = tuple(_native.STATE_SHAPE)

_DEVICES = ("auto", "cpu", "gpu")
_OBS_MODES = ("rgb", "state")


def state_space(state_time: bool = True) -> spaces.Box:
    """The single observation space of ``obs_mode="state"``: ``Box(low, high, (16,), float32)``
    with ``low = 0`` everywhere and ``high`` = ``inf`` for entries 0-4 and 6, 1 for entry 5 (the
    hand's closure) and entry 7 (t / T; 0 when ``state_time`` is off), 0 for the unused 8-15: the
    bounds ``src/sim/state.rs`` guarantees (module doc)."""
    high = np.full(STATE_SHAPE, np.inf, np.float32)
    high[5] = 1.0
    high[7] = 1.0 if state_time else 0.0
    high[8:] = 0.0
    return spaces.Box(np.zeros(STATE_SHAPE, np.float32), high, STATE_SHAPE, np.float32)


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
        obs_mode: ``"rgb"`` (the frames, ``Box(0, 255, (3, 32, 64), uint8)``) or ``"state"``
            (the world's state, ``(16,)`` float32, :func:`state_space`; layout in the module doc
            and ``src/sim/state.rs``). In state mode nothing is rendered: ``device`` is checked
            but no GPU is opened, and :attr:`device` is ``"cpu"``.
        state_time: ``obs_mode="state"`` only: entry 7 of the state is t / T (the trainer's
            ``state_time``); ``False`` leaves it 0. Ignored in rgb mode.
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
        obs_mode: str = "rgb",
        state_time: bool = True,
    ):
        if not isinstance(obs_mode, str) or obs_mode not in _OBS_MODES:
            raise ValueError(f"obs_mode must be one of {', '.join(_OBS_MODES)}; got {obs_mode!r}")
        if not isinstance(state_time, (bool, np.bool_)):
            raise ValueError(f"state_time must be a bool, got {state_time!r}")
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
            obs_mode,
            bool(state_time),
        )
        self.num_envs = num_envs
        self.obs_mode = obs_mode
        self.state_time = bool(state_time) if obs_mode == "state" else None
        if obs_mode == "state":
            self.single_observation_space = state_space(bool(state_time))
        else:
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
        truncated, info)``: obs ``(num_envs, 3, 32, 64)`` uint8 (rgb) or ``(num_envs, 16)``
        float32 (state); ``info["success"]``, ``info["toppled"]`` per environment, and, where an
        episode ended, ``info["final_obs"]`` (an object array: at those environments the frame or
        state it ended in, shaped as one observation; ``None`` elsewhere) and
        ``info["final_info"]`` (SAME_STEP)."""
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
        return (
            f"GraspVectorEnv(num_envs={self.num_envs}, obs_mode={self.obs_mode!r}, "
            f"device={where!r})"
        )
