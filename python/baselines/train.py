#!/usr/bin/env python3
"""SAC or PPO of Stable-Baselines3 on lagrasp's grasp world (issue 39): what a user would reach
for instead of Deep ICAC, trained on ``lagrasp.GraspVectorEnv`` through ``lagrasp.sb3``.

    python python/baselines/train.py --algo sac --obs-mode state --seed 101 \\
        --env-steps 330000 --out runs/baselines/sac-state-s101

The hyperparameters are SB3's own defaults, with the two changes that keep their per-transition
meaning with 8 environments (README.md, "Hyperparameters"); ``--set KEY=VALUE`` overrides one
(recorded in config.json). What it writes into ``--out``:

- ``config.json``: algorithm, every hyperparameter (SB3's defaults filled in), seed, scene,
  versions, the command; ``scene.toml``: the scene (``lagrasp --scene`` reads it).
- ``metrics.csv``: one row per finished training episode, columns named as the Rust trainer's
  ``metrics.csv`` where they mean the same (``episode, env, ext_return, success, toppled, steps,
  wall_s``) and ``env_steps`` (environment steps of all worlds when the episode ended).
- ``eval.csv``: every ``--eval-every`` training episodes, the deterministic policy on
  ``--eval-episodes`` episodes of the trainer's greedy-evaluation placements (``EVAL_SEED``),
  in the Rust ``eval.csv``'s columns.
- ``held_out.json``: at the end, the deterministic policy on 200 held-out placements (the Rust
  runs' ``HELD_OUT_SEED``, which no training seed uses), then under sigma = 0.35 noise; the keys
  of the Rust ``held_out.json``. ``summary.json``: totals (``done.json``'s keys where they mean
  the same; not named ``done.json``, which ``lagrasp report`` reads as a Rust run).
- ``policy.zip``: the final acting network, SB3's ``BasePolicy.save`` of SAC's actor or PPO's
  policy (no critic, optimiser or buffer: ``stable_baselines3.sac.policies.Actor.load`` /
  ``stable_baselines3.common.policies.ActorCriticPolicy.load``, then ``.predict``).
- ``checkpoint/``: every ``--checkpoint-every`` env steps, and when the process gets SIGTERM or
  SIGINT (then it stops, exit status 3), the whole model (SB3's ``save``, ``model.zip``), the
  filled part of SAC's replay buffer (``replay_buffer.npz``, compressed) and the logs' lengths.
  A run started again on the same folder resumes from it. One more is written when training
  ends (a kill in the held-out evaluation loses that alone); all are removed when the run
  finishes, unless ``--keep-checkpoint``: then a later call with a larger ``--env-steps`` goes
  on. ``carry.sh`` moves unfinished folders to another machine through git.
- ``sb3_log/<env steps at start>/progress.csv``: SB3's own logger (losses, entropy coefficient).
"""

from __future__ import annotations

import argparse
import ast
import fcntl
import inspect
import json
import math
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from collections import deque
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from lagrasp import evaluate

METRICS_HEADER = "episode,env,ext_return,success,toppled,steps,wall_s,env_steps"
EVAL_HEADER = "episodes,env_steps,success_rate,topple_rate,mean_return,mean_steps"
CKPT, CKPT_NEW, CKPT_OLD = "checkpoint", "checkpoint.new", "checkpoint.old"
#: The replay buffer's arrays that a checkpoint keeps (SB3's ``ReplayBuffer``, in its layout
#: ``[buffer_size // n_envs, n_envs, ...]``).
BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
#: Keys of config.json that a resumed run must share with the folder's run.
SAME_RUN = ("algo", "obs_mode", "seed", "envs", "scene", "state_time", "time_limit", "policy",
            "hyperparameters")
#: SB3 constructor arguments that are no hyperparameters.
NOT_HYPER = {"policy", "env", "verbose", "seed", "device", "_init_setup_model", "tensorboard_log"}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algo", choices=["sac", "ppo"], required=True)
    p.add_argument("--obs-mode", choices=["state", "rgb"], default="state")
    p.add_argument("--seed", type=int, default=1,
                   help="master seed of the worlds (the Rust run of the same seed sees the same "
                        "first placements), the networks and the exploration")
    p.add_argument("--env-steps", type=int, required=True,
                   help="environment steps over all worlds (PPO completes its last rollout)")
    p.add_argument("--episodes", type=int, default=None,
                   help="also stop after this many training episodes")
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--scene", default="nico_grasp_calibrated")
    p.add_argument("--state-time", choices=["true", "false"], default="true",
                   help="state mode: entry 7 is t / T (the v8/v9 protocols' state_time)")
    p.add_argument("--time-limit", choices=["bootstrap", "terminal"], default="bootstrap",
                   help="bootstrap: the T-step limit is TimeLimit.truncated (SB3's convention); "
                        "terminal: an end like a grasp (the Rust trainer's time_limit option)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one hyperparameter (a Python literal), e.g. --set n_steps=64")
    p.add_argument("--checkpoint-every", type=int, default=10_000, help="env steps (0: never)")
    p.add_argument("--eval-every", type=int, default=100, help="training episodes (0: never)")
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--held-out-episodes", type=int, default=evaluate.HELD_OUT_EPISODES)
    p.add_argument("--threads", type=int, default=1, help="the worlds' physics/render threads")
    p.add_argument("--torch-threads", type=int, default=1)
    p.add_argument("--device", default="cpu", help="torch device")
    p.add_argument("--render-device", default="cpu", help="GraspVectorEnv's device (rgb mode)")
    p.add_argument("--keep-checkpoint", action="store_true")
    p.add_argument("--print-every", type=float, default=30.0, help="seconds between progress lines")
    # Tests: stop (as a killed run would) after the first checkpoint at or past N env steps.
    p.add_argument("--halt-after-checkpoint", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--halt-before-held-out", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    a.state_time = a.state_time == "true"
    for name in ("env_steps", "envs", "eval_episodes", "held_out_episodes", "torch_threads"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be at least 1")
    if a.episodes is not None and a.episodes < 1:
        p.error("--episodes must be at least 1")
    return a


# -- hyperparameters ----------------------------------------------------------------------------


def hyperparameters(algo: str, obs_mode: str, env_steps: int, envs: int):
    """The policy name, the constructor arguments that differ from SB3's defaults, and why.
    README.md, "Hyperparameters", is the reference."""
    import lagrasp.sb3 as lsb3

    policy = "MlpPolicy" if obs_mode == "state" else "CnnPolicy"
    kw: dict[str, Any] = {}
    why: dict[str, str] = {}
    if algo == "sac":
        kw["gradient_steps"] = -1
        why["gradient_steps"] = (
            "-1: one gradient step per environment step collected, SAC's default ratio "
            "(train_freq=1, gradient_steps=1 with one environment); with 8 environments the "
            "default 1 would be one per 8 transitions")
        kw["buffer_size"] = min(1_000_000, env_steps + envs)
        why["buffer_size"] = (
            "min(default 1e6, env steps + envs): the default while a run never fills it (SB3 "
            "allocates it whole: 1e6 frames and next frames would be 12 GB)")
    else:
        kw["n_steps"] = max(1, 2048 // envs)
        why["n_steps"] = (
            "2048 / envs: one rollout is 2048 transitions as with the default n_steps=2048 and "
            "one environment (n_steps counts per environment)")
    if obs_mode == "rgb":
        kw["policy_kwargs"] = {"features_extractor_class": lsb3.GraspCNN,
                               "features_extractor_kwargs": {"features_dim": 512}}
        why["policy_kwargs"] = (
            "GraspCNN (lagrasp.sb3): SB3's NatureCNN does not fit a 32x64 frame; same layers "
            "with 3x3 stride-2 kernels, features_dim 512 as NatureCNN's")
    return policy, kw, why


def parse_overrides(items: list[str]) -> dict[str, Any]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set takes KEY=VALUE, got {item!r}")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, type):
        return f"{v.__module__}.{v.__qualname__}"
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return repr(v)


def effective(cls, kwargs: dict[str, Any]) -> dict[str, Any]:
    """Every hyperparameter of ``cls``: its signature's defaults, updated by ``kwargs``."""
    d = {k: p.default for k, p in inspect.signature(cls.__init__).parameters.items()
         if p.default is not inspect.Parameter.empty and k not in NOT_HYPER}
    d.update(kwargs)
    return jsonable(d)


def versions() -> dict[str, str]:
    v = {"python": platform.python_version()}
    for pkg in ("lagrasp", "stable-baselines3", "torch", "numpy", "gymnasium"):
        try:
            v[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            v[pkg] = "not installed"
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
        v["lagrasp_commit"] = head + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        pass
    return v


# -- the run folder -----------------------------------------------------------------------------


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def keep_rows(path: Path, header: str, rows: int) -> None:
    """``path`` with its header and its first ``rows`` rows (a resume drops the rows logged after
    its checkpoint, which the resumed run logs again); a new file with the header if absent."""
    if not path.exists():
        path.write_text(header + "\n")
        return
    lines = path.read_text().splitlines()
    if not lines or lines[0] != header:
        raise SystemExit(f"{path}: its header is not {header!r}")
    if len(lines) - 1 < rows:
        raise SystemExit(f"{path} has {len(lines) - 1} rows, its checkpoint counts {rows}")
    write_atomic(path, "\n".join(lines[: rows + 1]) + "\n")


def find_checkpoint(out: Path) -> Path | None:
    """The folder's last complete checkpoint (a checkpoint is written whole into checkpoint.new,
    then swapped in: one interrupted mid-swap left checkpoint.old)."""
    for name in (CKPT, CKPT_OLD):
        if (out / name / "state.json").exists():
            return out / name
    return None


def save_buffer(rb, path: Path) -> None:
    """The filled rows of SAC's replay buffer, compressed (``np.savez_compressed``), with its
    write position: 20 to 60 times smaller than SB3's ``save_replay_buffer``, which pickles the
    whole allocation (a 50,000-step rgb buffer is 600 MB of frames, mostly of a still scene)."""
    n = rb.buffer_size if rb.full else rb.pos
    arrays = {k: getattr(rb, k)[:n] for k in BUFFER_ARRAYS
              if getattr(rb, k, None) is not None}
    with open(path, "wb") as f:
        # SB3's rb.buffer_size counts rows of n_envs transitions.
        np.savez_compressed(f, pos=np.int64(rb.pos), full=np.bool_(rb.full),
                            buffer_size=np.int64(rb.buffer_size), n_envs=np.int64(rb.n_envs),
                            **arrays)


def load_buffer(rb, path: Path) -> None:
    """Fills ``rb`` (the buffer of a model just loaded, allocated by its hyperparameters) from
    :func:`save_buffer`'s file; a buffer of another size or layout is refused."""
    with np.load(path) as z:
        size, n_envs = int(z["buffer_size"]), int(z["n_envs"])
        if (size, n_envs) != (rb.buffer_size, rb.n_envs):
            raise SystemExit(f"{path}: {size} rows x {n_envs} envs, the model's buffer is "
                             f"{rb.buffer_size} x {rb.n_envs}")
        for k in BUFFER_ARRAYS:
            if getattr(rb, k, None) is None:
                continue
            if k not in z.files:
                raise SystemExit(f"{path}: no array {k!r}")
            a = z[k]
            dst = getattr(rb, k)
            if a.shape[1:] != dst.shape[1:] or a.shape[0] > dst.shape[0] or a.dtype != dst.dtype:
                raise SystemExit(f"{path}: {k} is {a.dtype}{a.shape}, the buffer's "
                                 f"{dst.dtype}{dst.shape}")
            dst[: a.shape[0]] = a
        rb.pos, rb.full = int(z["pos"]), bool(z["full"])


class StopSignal:
    """SIGTERM or SIGINT asks for a stop: training goes on to the next point where a checkpoint
    can be written (at most one update away), writes it and stops with exit status 3, so that
    the same command resumes there. A second signal is handled as Python's default."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self.previous = {s: signal.signal(s, self.handle) for s in (signal.SIGTERM, signal.SIGINT)}

    def handle(self, signum, frame) -> None:
        if self.signal is not None:
            self.restore()
            signal.raise_signal(signum)
            return
        self.signal = signum
        print(f"{signal.Signals(signum).name}: stopping at the next checkpoint", flush=True)

    def restore(self) -> None:
        for s, h in self.previous.items():
            signal.signal(s, h)


class Logger:
    """metrics.csv, eval.csv, checkpoints and held-out evaluations of one run (an SB3 callback
    calls :meth:`on_step` after every lockstep and :meth:`on_rollout_start` between updates)."""

    def __init__(self, args, model, state: dict[str, Any], eval_kwargs: dict[str, Any],
                 stop: StopSignal, checkpoint_steps: int | None):
        self.args, self.model, self.stop = args, model, stop
        self.episodes = state["episodes"]
        self.evals = state["evals"]
        self.eval_mark = state["eval_mark"]
        self.wall0 = state["wall_s"]
        self.resumes = state.get("resumes", 0)
        self.eval_kwargs = eval_kwargs
        every = args.checkpoint_every
        steps = model.num_timesteps
        self.next_ckpt = (steps // every + 1) * every if every > 0 else math.inf
        self.recent: deque[bool] = deque(maxlen=100)
        for row in (args.out / "metrics.csv").read_text().splitlines()[1:][-100:]:
            self.recent.append(row.split(",")[3] == "1")
        self.metrics = open(args.out / "metrics.csv", "a", buffering=1)
        self.eval_file = open(args.out / "eval.csv", "a", buffering=1)
        self.t0 = time.perf_counter()
        self.steps0 = steps
        self.last_print = self.t0
        self.halted = False
        #: env steps of the folder's last checkpoint (the one resumed from), None before one.
        self.checkpoint_steps = checkpoint_steps

    def wall_s(self) -> float:
        return self.wall0 + time.perf_counter() - self.t0

    def on_step(self, dones: np.ndarray, infos: list[dict[str, Any]]) -> bool:
        steps = self.model.num_timesteps
        for i in np.flatnonzero(dones):
            if self.args.episodes is not None and self.episodes >= self.args.episodes:
                break
            info = infos[i]
            ep = info["episode"]
            self.metrics.write(
                f"{self.episodes},{i},{ep['r']:g},{int(info['success'])},{int(info['toppled'])},"
                f"{ep['l']},{self.wall_s():.3f},{steps}\n")
            self.episodes += 1
            self.recent.append(info["success"])
        every = self.args.eval_every
        if every > 0 and self.episodes // every > self.eval_mark // every:
            self.eval_mark = self.episodes // every * every
            e = evaluate.run_episodes(self.policy, self.args.eval_episodes,
                                      seed=evaluate.EVAL_SEED, **self.eval_kwargs)
            self.eval_file.write(
                f"{self.eval_mark},{steps},{e['success_rate']:g},{e['topple_rate']:g},"
                f"{e['mean_return']:g},{e['mean_steps']:g}\n")
            self.evals += 1
        now = time.perf_counter()
        if now - self.last_print >= self.args.print_every:
            self.last_print = now
            self.progress()
        if self.halted:
            return False
        return self.args.episodes is None or self.episodes < self.args.episodes

    def progress(self) -> None:
        steps = self.model.num_timesteps
        rate = (steps - self.steps0) / max(time.perf_counter() - self.t0, 1e-9)
        succ = 100.0 * np.mean(self.recent) if self.recent else 0.0
        print(f"{self.args.algo}-{self.args.obs_mode} s{self.args.seed}: env steps {steps}/"
              f"{self.args.env_steps}, episodes {self.episodes}, success(100) {succ:.0f}%, "
              f"{rate:.1f} env steps/s", flush=True)

    def on_rollout_start(self) -> None:
        """Between two updates (PPO: after one; SAC: after its gradient steps), where the model,
        its replay buffer and the logs agree: the checkpoint's moment."""
        steps = self.model.num_timesteps
        if self.stop.signal is not None:
            self.checkpoint()
            self.halted = True
            return
        if steps >= self.next_ckpt:
            self.checkpoint()
            every = self.args.checkpoint_every
            self.next_ckpt = (steps // every + 1) * every
            h = self.args.halt_after_checkpoint
            # A test's stand-in for a kill: the next lockstep is logged, then training stops.
            self.halted = h is not None and steps >= h

    def state(self) -> dict[str, Any]:
        return {"env_steps": int(self.model.num_timesteps), "episodes": self.episodes,
                "evals": self.evals, "eval_mark": self.eval_mark, "wall_s": self.wall_s(),
                "resumes": self.resumes}

    def checkpoint(self) -> None:
        out = self.args.out
        for f in (self.metrics, self.eval_file):
            if not f.closed:
                f.flush()
        new = out / CKPT_NEW
        shutil.rmtree(new, ignore_errors=True)
        new.mkdir()
        self.model.save(new / "model.zip")
        if getattr(self.model, "replay_buffer", None) is not None:
            save_buffer(self.model.replay_buffer, new / "replay_buffer.npz")
        (new / "state.json").write_text(json.dumps(self.state(), indent=2) + "\n")
        old = out / CKPT_OLD
        shutil.rmtree(old, ignore_errors=True)
        if (out / CKPT).exists():
            os.replace(out / CKPT, old)
        os.replace(new, out / CKPT)
        shutil.rmtree(old, ignore_errors=True)
        self.checkpoint_steps = int(self.model.num_timesteps)

    def policy(self, obs, env):
        return self.model.predict(obs, deterministic=True)[0]

    def close(self) -> None:
        self.metrics.close()
        self.eval_file.close()


def make_callback(logger: Logger):
    from stable_baselines3.common.callbacks import BaseCallback

    class Callback(BaseCallback):
        def _on_step(self) -> bool:
            return logger.on_step(self.locals["dones"], self.locals["infos"])

        def _on_rollout_start(self) -> None:
            logger.on_rollout_start()

    return Callback()


# -- main ---------------------------------------------------------------------------------------


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        import torch
        from stable_baselines3 import PPO, SAC
        from stable_baselines3.common.logger import configure
    except ImportError as e:
        raise SystemExit(f"train.py needs Stable-Baselines3 and PyTorch ({e}): "
                         "pip install stable-baselines3 (python/baselines/README.md)")

    import lagrasp.sb3 as lsb3

    torch.set_num_threads(args.torch_threads)
    algo_cls = {"sac": SAC, "ppo": PPO}[args.algo]
    policy, kwargs, why = hyperparameters(args.algo, args.obs_mode, args.env_steps, args.envs)
    overrides = parse_overrides(args.overrides)
    kwargs.update(overrides)
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out

    config = {
        "algo": args.algo,
        "library": "stable-baselines3",
        "obs_mode": args.obs_mode,
        "seed": args.seed,
        "envs": args.envs,
        "scene": args.scene,
        "state_time": args.state_time if args.obs_mode == "state" else None,
        "time_limit": args.time_limit,
        "policy": policy,
        "hyperparameters": effective(algo_cls, kwargs),
        "changed_from_defaults": {k: "--set" if k in overrides else why[k] for k in kwargs},
        "hyperparameter_source": (
            "stable-baselines3 " + metadata.version("stable-baselines3") + " defaults "
            "(its SAC/PPO signatures), changed only as changed_from_defaults says; "
            "python/baselines/README.md"),
        "env_steps": args.env_steps,
        "episodes": args.episodes,
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "eval_seed": evaluate.EVAL_SEED,
        "held_out_seed": evaluate.HELD_OUT_SEED,
        "held_out_episodes": args.held_out_episodes,
        "checkpoint_every": args.checkpoint_every,
        "threads": args.threads,
        "torch_threads": args.torch_threads,
        "device": args.device,
        "versions": versions(),
        "command": [sys.executable, *sys.argv] if argv is None else ["train.py", *argv],
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    config_file = out / "config.json"
    if config_file.exists():
        old = json.loads(config_file.read_text())
        # buffer_size follows --env-steps; a resumed SAC keeps the replay buffer it has.
        strip = lambda c: {**c, "hyperparameters": {k: v for k, v in c["hyperparameters"].items()
                                                    if k != "buffer_size"}}
        diff = [k for k in SAME_RUN if strip(old).get(k) != strip(config).get(k)]
        if diff:
            raise SystemExit(f"{out} holds another run (its config.json differs in {diff}); "
                             "use another --out")
        config["commands"] = old.get("commands", [old.get("command")]) + [config["command"]]
        if "buffer_size" in old["hyperparameters"] and find_checkpoint(out) is not None:
            config["hyperparameters"]["buffer_size"] = old["hyperparameters"]["buffer_size"]
    else:
        config["commands"] = [config["command"]]
    # One process per folder (carry.sh checks it too); the lock ends with the process.
    lock = open(out / "lock", "a")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        raise SystemExit(f"{out}: another train.py is running on it (it holds {out / 'lock'})")
    if (out / "summary.json").exists():
        s = json.loads((out / "summary.json").read_text())
        by_episodes = args.episodes is not None and s.get("episodes", 0) >= args.episodes
        if s.get("env_steps", 0) >= args.env_steps or by_episodes:
            print(f"{out}: finished ({s.get('env_steps')} env steps); nothing to do")
            (out / "lock").unlink()
            return 0
        if find_checkpoint(out) is None:
            raise SystemExit(f"{out} finished at {s.get('env_steps')} env steps without "
                             "--keep-checkpoint; a longer run needs a new --out")
        for f in ("summary.json", "held_out.json"):
            (out / f).unlink()
    write_atomic(config_file, json.dumps(config, indent=2) + "\n")

    env_kwargs = dict(scene=args.scene, device=args.render_device, threads=args.threads,
                      obs_mode=args.obs_mode, state_time=args.state_time)
    venv = lsb3.make_vec_env(args.envs, seed=args.seed, time_limit=args.time_limit, **env_kwargs)
    (out / "scene.toml").write_text(venv.env.scene_toml)

    ckpt = find_checkpoint(out)
    if ckpt is not None:
        state = json.loads((ckpt / "state.json").read_text())
        model = algo_cls.load(ckpt / "model.zip", env=venv, device=args.device)
        if (ckpt / "replay_buffer.npz").exists():
            load_buffer(model.replay_buffer, ckpt / "replay_buffer.npz")
        elif (ckpt / "replay_buffer.pkl").exists():  # checkpoints written before 2026-12-25
            model.load_replay_buffer(ckpt / "replay_buffer.pkl")
        state["resumes"] = state.get("resumes", 0) + 1
        # New placements and exploration after a resume (a fresh seed would replay the first).
        model.set_random_seed((args.seed * 1_000_003 + state["env_steps"]) % 2**32)
        print(f"{out}: resuming at {state['env_steps']} env steps, {state['episodes']} episodes "
              f"(from {ckpt.name})", flush=True)
    else:
        for f in ("metrics.csv", "eval.csv"):
            (out / f).unlink(missing_ok=True)
        state = {"env_steps": 0, "episodes": 0, "evals": 0, "eval_mark": 0, "wall_s": 0.0}
        model = algo_cls(policy, venv, seed=args.seed, device=args.device, verbose=0, **kwargs)
    keep_rows(out / "metrics.csv", METRICS_HEADER, state["episodes"])
    keep_rows(out / "eval.csv", EVAL_HEADER, state["evals"])
    model.set_logger(configure(str(out / "sb3_log" / str(state["env_steps"])), ["csv"]))

    eval_kwargs = dict(env_kwargs, envs=args.envs)
    stop = StopSignal()
    logger = Logger(args, model, state, eval_kwargs, stop,
                    checkpoint_steps=state["env_steps"] if ckpt is not None else None)
    remaining = args.env_steps - model.num_timesteps
    try:
        if remaining > 0:
            model.learn(total_timesteps=remaining, callback=make_callback(logger),
                        reset_num_timesteps=False)
    finally:
        logger.close()
        stop.restore()
    if logger.halted:
        why = f" ({signal.Signals(stop.signal).name})" if stop.signal is not None else ""
        print(f"{out}: halted{why} after the checkpoint at {logger.checkpoint_steps} env steps; "
              "the same command resumes there", flush=True)
        return 3
    if stop.signal is not None:  # the signal came after the last update: finish as usual
        print(f"{signal.Signals(stop.signal).name} came after the last update; finishing",
              flush=True)
    logger.progress()
    train_wall = logger.wall_s()
    # The trained model's checkpoint, so that a kill during the held-out evaluation costs that
    # evaluation only (the same command then finds no steps left); removed at the end unless
    # --keep-checkpoint.
    if logger.checkpoint_steps != model.num_timesteps:
        logger.checkpoint()
    if args.halt_before_held_out:  # a test's stand-in for a kill in the held-out evaluation
        return 3
    # The acting network alone (no critic, optimiser or buffer): SAC's actor, PPO's policy.
    (model.actor if args.algo == "sac" else model.policy).save(str(out / "policy.zip"))

    t = time.perf_counter()
    h = evaluate.held_out(logger.policy, args.held_out_episodes, **env_kwargs)
    held_wall = time.perf_counter() - t
    write_atomic(out / "held_out.json", json.dumps(h, indent=2) + "\n")

    rows = (out / "metrics.csv").read_text().splitlines()[1:]
    ret = np.array([float(r.split(",")[2]) for r in rows]) if rows else np.zeros(0)
    succ = np.array([r.split(",")[3] == "1" for r in rows]) if rows else np.zeros(0)
    summary = {
        "episodes": len(rows),
        "env_steps": int(model.num_timesteps),
        "wall_s": train_wall,
        "env_steps_per_s": (model.num_timesteps / train_wall) if train_wall > 0 else None,
        "mean_ext_return": float(ret.mean()) if len(ret) else None,
        "success_rate": float(succ.mean()) if len(succ) else None,
        "held_out_success_rate": h["success_rate"],
        "held_out_wall_s": held_wall,
        "resumes": state.get("resumes", 0),
        "stopped_by": ("episodes" if args.episodes is not None and len(rows) >= args.episodes
                       else "env_steps"),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    write_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    if not args.keep_checkpoint:
        shutil.rmtree(out / CKPT, ignore_errors=True)
        shutil.rmtree(out / CKPT_OLD, ignore_errors=True)
    (out / "lock").unlink(missing_ok=True)  # a finished folder is committed as it is
    print(f"{out}: {summary['env_steps']} env steps, {summary['episodes']} episodes in "
          f"{train_wall:.0f} s ({summary['env_steps_per_s']:.1f} env steps/s); held-out success "
          f"{100 * h['success_rate']:.1f}%, topples {100 * h['topple_rate']:.1f}%", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
