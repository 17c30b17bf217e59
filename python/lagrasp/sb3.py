"""GraspVectorEnv as a Stable-Baselines3 ``VecEnv`` (issue 39), and a small CNN for its frames.

Stable-Baselines3 (SB3) takes its own vectorised-env type, ``stable_baselines3.common.vec_env.
VecEnv``, not Gymnasium's ``VectorEnv``. :class:`SB3VecEnv` wraps one :class:`lagrasp.
GraspVectorEnv` (its N worlds stepped in lockstep in Rust) as one; nothing is copied per world
and no subprocess is started.

SB3 is imported only when :class:`SB3VecEnv` or :class:`GraspCNN` is first used, so
``import lagrasp`` and ``import lagrasp.sb3`` work without it (``pip install stable-baselines3``;
``python/baselines/README.md``).

What the adapter maps, per step (``step_wait``):

- ``dones[i] = terminated[i] or truncated[i]``. Both environments auto-reset in the same step
  (GraspVectorEnv's ``AutoresetMode.SAME_STEP`` is SB3's convention too): the observation
  returned at ``i`` is the next episode's first.
- ``infos[i]["terminal_observation"]``: where an episode ended, the observation it ended in,
  GraspVectorEnv's ``info["final_obs"][i]``. SB3's SAC stores it as the transition's next
  observation, and PPO bootstraps from it at a truncation.
- ``infos[i]["TimeLimit.truncated"]``: with ``time_limit="bootstrap"`` (the default), true where
  the episode ended by the T-step limit alone (truncated and not terminated), so SAC's replay
  buffer (``handle_timeout_termination``) and PPO bootstrap the value past the limit, as Gymnasium's
  ``TimeLimit`` and SB3's ``DummyVecEnv`` mark it. With ``time_limit="terminal"`` it is always
  false: the limit is an end like a grasp or a topple (the Rust trainer's
  ``time_limit = "terminal"``, right when the state holds t / T).
- ``infos[i]["success"]``, ``["toppled"]`` every step; where an episode ended also
  ``["is_success"]`` (SB3 logs its rate) and ``["episode"] = {"r", "l", "t"}`` (return, length,
  seconds since the adapter was built), what SB3's ``Monitor`` wrapper adds, so SB3's
  ``rollout/ep_rew_mean`` logs work without one.

``get_attr``, ``set_attr`` and ``env_method`` act on the one GraspVectorEnv (which holds every
world) and return its answer once per index asked; ``env_is_wrapped`` is false (no Gymnasium
wrapper is inside).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from . import GraspVectorEnv

__all__ = ["SB3VecEnv", "GraspCNN", "make_vec_env", "TIME_LIMITS"]

#: ``time_limit`` values of :class:`SB3VecEnv` (the Rust trainer's ``time_limit`` option).
TIME_LIMITS = ("bootstrap", "terminal")

_INSTALL = (
    "lagrasp.sb3 needs Stable-Baselines3 (and PyTorch): pip install stable-baselines3 "
    "(python/baselines/README.md)"
)


def _sb3():
    try:
        from stable_baselines3.common import torch_layers, vec_env
    except ImportError as e:
        raise ImportError(f"{_INSTALL}; importing it failed: {e}") from e
    return vec_env, torch_layers


def _build_vec_env():
    vec_env, _ = _sb3()

    class SB3VecEnv(vec_env.VecEnv):
        """A :class:`lagrasp.GraspVectorEnv` as an SB3 ``VecEnv`` (module doc).

        Args:
            env: the GraspVectorEnv (``obs_mode`` "rgb" or "state"); the adapter owns it and
                closes it in :meth:`close`.
            time_limit: ``"bootstrap"`` (mark the T-step limit ``TimeLimit.truncated``) or
                ``"terminal"`` (treat it as an end of the task).
        """

        def __init__(self, env: GraspVectorEnv, time_limit: str = "bootstrap"):
            if not isinstance(env, GraspVectorEnv):
                raise TypeError(f"env must be a lagrasp.GraspVectorEnv, got {type(env).__name__}")
            if time_limit not in TIME_LIMITS:
                raise ValueError(
                    f"time_limit must be one of {', '.join(TIME_LIMITS)}; got {time_limit!r}"
                )
            self.env = env
            self.time_limit = time_limit
            self.render_mode = None
            super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)
            self._actions: Any = None
            self._returns = np.zeros(env.num_envs)
            self._lengths = np.zeros(env.num_envs, dtype=np.int64)
            self._t0 = time.perf_counter()

        # -- VecEnv ---------------------------------------------------------------------------

        def reset(self):
            """New episodes in every world. After ``seed(s)`` (SB3 sets seeds ``s, s+1, ...``
            per environment), the master seed is ``s``: GraspVectorEnv derives each world's seed
            from one master seed, so the episodes are those of ``GraspVectorEnv(N, seed=s)`` and
            of the Rust trainer's run of seed ``s``. Without one, each world draws its next
            placement from its own stream."""
            if any(self._options):
                raise ValueError(f"GraspVectorEnv takes no reset options, got {self._options!r}")
            obs, _ = self.env.reset(seed=self._seeds[0])
            self._reset_seeds()
            self._reset_options()
            self._returns[:] = 0.0
            self._lengths[:] = 0
            self.reset_infos = [{} for _ in range(self.num_envs)]
            return obs

        def step_async(self, actions: np.ndarray) -> None:
            self._actions = actions

        def step_wait(self):
            actions, self._actions = self._actions, None
            if actions is None:
                raise RuntimeError("step_wait() without step_async()")
            a = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, 2)
            obs, reward, terminated, truncated, info = self.env.step(a)
            dones = terminated | truncated
            self._returns += reward
            self._lengths += 1
            bootstrap = self.time_limit == "bootstrap"
            success, toppled = info["success"], info["toppled"]
            now = time.perf_counter() - self._t0
            infos: list[dict[str, Any]] = []
            for i in range(self.num_envs):
                d: dict[str, Any] = {
                    "success": bool(success[i]),
                    "toppled": bool(toppled[i]),
                    "TimeLimit.truncated": bool(bootstrap and truncated[i] and not terminated[i]),
                }
                if dones[i]:
                    d["terminal_observation"] = info["final_obs"][i]
                    d["is_success"] = bool(success[i])
                    d["episode"] = {
                        "r": float(self._returns[i]),
                        "l": int(self._lengths[i]),
                        "t": round(now, 6),
                    }
                    self._returns[i] = 0.0
                    self._lengths[i] = 0
                infos.append(d)
            return obs, reward.astype(np.float32), dones, infos

        def close(self) -> None:
            self.env.close()

        def get_attr(self, attr_name: str, indices=None) -> list[Any]:
            return [getattr(self.env, attr_name) for _ in self._get_indices(indices)]

        def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
            setattr(self.env, attr_name, value)

        def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
            out = getattr(self.env, method_name)(*method_args, **method_kwargs)
            return [out for _ in self._get_indices(indices)]

        def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
            return [False for _ in self._get_indices(indices)]

        def get_images(self):
            raise NotImplementedError("GraspVectorEnv renders no images besides rgb observations")

        def __repr__(self) -> str:
            return f"SB3VecEnv({self.env!r}, time_limit={self.time_limit!r})"

    SB3VecEnv.__module__ = __name__
    return SB3VecEnv


def _build_cnn():
    _, torch_layers = _sb3()
    import torch as th
    from torch import nn

    class GraspCNN(torch_layers.BaseFeaturesExtractor):
        """Features of a ``(3, 32, 64)`` uint8 frame for SB3's ``CnnPolicy``.

        SB3's default ``NatureCNN`` (8x8 stride 4, 4x4 stride 2, 3x3 stride 1, no padding) is
        made for 84x84 Atari frames: on 32x64 its third layer gets a 2x6 input and the
        constructor fails. This keeps its layout, three ReLU convolutions of 32, 64 and 64
        channels and one dense ReLU layer of ``features_dim`` (NatureCNN's 512), with 3x3
        kernels, stride 2 and zero padding 1: 32x64 -> 16x32 -> 8x16 -> 4x8, 2048 features into
        the dense layer (NatureCNN: 84x84 -> 7x7, 3136). About 5 M multiply-adds a frame,
        Deep ICAC's encoder's order (4 M, ``src/agent/nets.rs``). SB3 scales the uint8 frame
        to [0, 1] before it (``normalize_images``)."""

        def __init__(self, observation_space, features_dim: int = 512):
            super().__init__(observation_space, features_dim)
            c = observation_space.shape[0]
            self.cnn = nn.Sequential(
                nn.Conv2d(c, 32, kernel_size=3, stride=2, padding=1),
                nn.ReLU(),
                nn.Conv2d(32, 64, kernel_size=3, stride=2, padding=1),
                nn.ReLU(),
                nn.Conv2d(64, 64, kernel_size=3, stride=2, padding=1),
                nn.ReLU(),
                nn.Flatten(),
            )
            with th.no_grad():
                n = self.cnn(th.zeros((1, *observation_space.shape))).shape[1]
            self.linear = nn.Sequential(nn.Linear(n, features_dim), nn.ReLU())

        def forward(self, observations):
            return self.linear(self.cnn(observations))

    GraspCNN.__module__ = __name__
    return GraspCNN


_BUILDERS = {"SB3VecEnv": _build_vec_env, "GraspCNN": _build_cnn}


def _class(name: str):
    cls = globals().get(name)
    if cls is None:
        cls = _BUILDERS[name]()
        cls.__qualname__ = name
        globals()[name] = cls
    return cls


def __getattr__(name: str):
    # PEP 562: the classes subclass SB3's, so they are built (and SB3 imported) on first use and
    # kept in the module, where pickle and SB3's load find them by name.
    if name in _BUILDERS:
        return _class(name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def make_vec_env(
    num_envs: int = 8,
    *,
    time_limit: str = "bootstrap",
    **kwargs: Any,
):
    """``SB3VecEnv(GraspVectorEnv(num_envs, **kwargs), time_limit)``."""
    return _class("SB3VecEnv")(GraspVectorEnv(num_envs, **kwargs), time_limit=time_limit)
