"""The standard-library baselines of issue 39: ``lagrasp.evaluate`` (the Rust runs' evaluation
placements), the Stable-Baselines3 adapter ``lagrasp.sb3``, and ``python/baselines/train.py``
trained for a few hundred steps.

Stable-Baselines3 (and PyTorch) are not installed by ``python/test.sh`` (CI): the tests that need
them skip without them (``pytest.importorskip``); the rest run everywhere.
``python/baselines/README.md`` says how to install them. The placement test needs the
``lagrasp`` binary, as ``test_vector_env.py``'s bit-for-bit test does.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lagrasp import GraspVectorEnv, evaluate

ROOT = Path(__file__).resolve().parents[2]
TRAIN = ROOT / "python" / "baselines" / "train.py"
SCENE = "nico_grasp_calibrated"


def lagrasp_bin() -> str:
    path = os.environ.get("LAGRASP_BIN") or str(ROOT / "target" / "release" / "lagrasp")
    assert Path(path).is_file(), f"no lagrasp binary at {path}: run `cargo build --release`"
    return path


def need_sb3():
    return pytest.importorskip("stable_baselines3")


def scripted(obs, env):
    return env.scripted_actions()


# -- without SB3 --------------------------------------------------------------------------------


def test_lagrasp_imports_without_sb3_and_says_how_to_get_it():
    code = r"""
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("stable_baselines3", "torch"):
            raise ImportError(f"blocked {name}")
sys.meta_path.insert(0, Block())
import lagrasp, lagrasp.sb3, lagrasp.evaluate
assert "stable_baselines3" not in sys.modules and "torch" not in sys.modules
for name in ("SB3VecEnv", "GraspCNN"):
    try:
        getattr(lagrasp.sb3, name)
    except ImportError as e:
        assert "pip install stable-baselines3" in str(e), e
    else:
        raise AssertionError(name + " without SB3")
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


@pytest.mark.parametrize("seed", [evaluate.HELD_OUT_SEED, evaluate.EVAL_SEED])
def test_evaluation_plays_the_rust_evaluations_placements(tmp_path, seed):
    """run_episodes keeps the episodes ``lagrasp eval`` (the library's run_episodes_with, which
    held_out.json and eval.csv use) keeps: the same worlds, placements, lengths and outcomes."""
    assert evaluate.HELD_OUT_SEED == 7525352680981886001  # report::HELD_OUT_SEED
    assert evaluate.EVAL_SEED == 7311138163502969905  # train::EVAL_SEED
    n = 20
    trace = tmp_path / "trace.csv"
    want = json.loads(subprocess.run(
        [lagrasp_bin(), "eval", "--scene", SCENE, "--seed", str(seed), "--episodes", str(n),
         "--envs", "8", "--threads", "1", "--device", "cpu", "--json", "--trace", str(trace)],
        check=True, capture_output=True, text=True).stdout)
    record: list = []
    got = evaluate.run_episodes(scripted, n, seed=seed, scene=SCENE, envs=8, record=record)
    for k in ("episodes", "success_rate", "topple_rate", "mean_return", "mean_steps"):
        assert got[k] == pytest.approx(want[k]), k
    rows = list(csv.DictReader(trace.open()))
    steps: dict = {}
    for r in rows:
        key = (int(r["env"]), int(r["episode"]))
        steps[key] = steps.get(key, 0) + 1
        if r["step"] == "0":
            steps[key, "glass"] = float(r["glass_deg"])
    assert len(record) == n
    for e in record:
        key = (e["env"], e["episode"])
        assert e["steps"] == steps[key], key
        assert e["glass_deg"] == pytest.approx(steps[key, "glass"], abs=1e-4), key
    assert got["parked_rate"] == 0.0  # the oracle turns to the glass


def test_held_out_keys_and_parked():
    hold = lambda obs, env: np.tile(np.array([0.0, -1.0], np.float32), (env.num_envs, 1))
    h = evaluate.held_out(hold, 8, scene=SCENE)
    assert set(h) == {"seed", "episodes", "success_rate", "topple_rate", "mean_return",
                      "parked_rate", "mean_steps", "noisy"}
    assert h["seed"] == evaluate.HELD_OUT_SEED and h["episodes"] == 8
    assert h["parked_rate"] == 1.0 and h["mean_steps"] == 50 and h["success_rate"] == 0
    assert h["noisy"]["sigma"] == 0.35 and h["noisy"]["parked_rate"] < 1.0


# -- the adapter --------------------------------------------------------------------------------


def mixed(n, rng, oracle):
    """Env 0: the oracle (grasps: terminated); env 1: holds still (the time limit: truncated);
    the rest: uniform random (topples, misses)."""
    a = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    a[0] = oracle[0]
    a[1] = [0.0, -1.0]
    return a


@pytest.mark.parametrize("time_limit", ["bootstrap", "terminal"])
def test_adapter_maps_final_obs_dones_and_time_limits(time_limit):
    need_sb3()
    from stable_baselines3.common.vec_env import VecEnv

    import lagrasp.sb3 as lsb3

    n = 4
    kw = dict(scene=SCENE, device="cpu", threads=1, obs_mode="state")
    venv = lsb3.make_vec_env(n, seed=0, time_limit=time_limit, **kw)
    twin = GraspVectorEnv(n, seed=9, **kw)
    assert isinstance(venv, VecEnv) and venv.num_envs == n
    assert venv.observation_space == twin.single_observation_space
    assert venv.action_space == twin.single_action_space
    venv.seed(9)  # SB3's seed(s): the master seed s (envs get s, s+1, ... in SB3's bookkeeping)
    obs = venv.reset()
    assert np.array_equal(obs, twin.reset()[0])
    rng = np.random.default_rng(1)
    ret, length = np.zeros(n), np.zeros(n, int)
    ends = {"term": 0, "trunc": 0}
    for t in range(120):
        a = mixed(n, rng, twin.scripted_actions())
        obs, rew, dones, infos = venv.step(a)
        w_obs, w_rew, term, trunc, w_info = twin.step(a)
        assert np.array_equal(obs, w_obs) and np.array_equal(rew, w_rew.astype(np.float32))
        assert rew.dtype == np.float32 and dones.dtype == np.bool_
        assert np.array_equal(dones, term | trunc)
        ret += w_rew
        length += 1
        for i in range(n):
            d = infos[i]
            assert d["success"] == w_info["success"][i] and d["toppled"] == w_info["toppled"][i]
            want_trunc = bool(trunc[i] and not term[i]) and time_limit == "bootstrap"
            assert d["TimeLimit.truncated"] == want_trunc
            if dones[i]:
                fin = w_info["final_obs"][i]
                assert np.array_equal(d["terminal_observation"], fin)
                assert fin[7] == pytest.approx(length[i] / 50)  # the ended state's t / T
                assert obs[i][7] == 0.0  # the returned one is the next episode's first
                assert d["is_success"] == bool(w_info["success"][i])
                assert d["episode"]["r"] == ret[i] and d["episode"]["l"] == length[i]
                ends["term" if term[i] else "trunc"] += 1
                ret[i], length[i] = 0.0, 0
            else:
                assert "terminal_observation" not in d and "episode" not in d
    assert ends["term"] >= 5 and ends["trunc"] >= 2, ends
    assert venv.get_attr("max_steps") == [50] * n and venv.env_is_wrapped(object) == [False] * n
    assert venv.env_method("privileged", indices=[0])[0]["glass"].shape == (n, 3)
    venv.close()


def test_sac_replay_buffer_holds_the_ended_states_and_the_timeouts():
    """Through SB3's own SAC (warm-up actions from the action space): every stored next state is
    one step after its state, never the next episode's first (terminal_observation), and SB3's
    timeouts are exactly the transitions that ended by the limit alone."""
    need_sb3()
    from stable_baselines3 import SAC

    import lagrasp.sb3 as lsb3

    n = 4
    venv = lsb3.make_vec_env(n, seed=2, scene=SCENE, device="cpu", threads=1, obs_mode="state")
    model = SAC("MlpPolicy", venv, learning_starts=10**6, buffer_size=4000, seed=2, device="cpu")
    rng = np.random.default_rng(0)
    calls = [0]

    def sample():  # per lockstep SB3 calls it once per world, in order
        i = calls[0] % n
        calls[0] += 1
        return np.array([0.0, -1.0], np.float32) if i == 0 else rng.uniform(-1, 1, 2).astype(np.float32)

    model.action_space.sample = sample
    model.learn(total_timesteps=4 * 130)
    rb = model.replay_buffer
    k = rb.pos
    o, o2 = rb.observations[:k], rb.next_observations[:k]
    r, d, timeouts = rb.rewards[:k], rb.dones[:k].astype(bool), rb.timeouts[:k].astype(bool)
    np.testing.assert_allclose(o2[..., 7], o[..., 7] + 1 / 50, atol=1e-6)
    assert np.array_equal(timeouts, d & (r == 0))
    assert timeouts[:, 0].sum() >= 2 and (d & (r != 0)).sum() >= 5
    assert (o2[..., 7][timeouts] == 1.0).all()


# -- train.py -----------------------------------------------------------------------------------


def train(out: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(TRAIN), "--out", str(out), "--eval-every", "5",
           "--eval-episodes", "8", "--held-out-episodes", "16", *args]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if check:
        assert p.returncode == 0, p.stdout + p.stderr
    return p


def check_run(out: Path, algo: str, obs_mode: str) -> list[dict]:
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert (out / "metrics.csv").read_text().splitlines()[0] == (
        "episode,env,ext_return,success,toppled,steps,wall_s,env_steps")
    assert len(rows) >= 3
    assert [int(r["episode"]) for r in rows] == list(range(len(rows)))
    for r in rows:
        assert all(math.isfinite(float(v)) for v in r.values()), r
        assert float(r["ext_return"]) in (-10.0, 0.0, 10.0)
        assert r["success"] in "01" and r["toppled"] in "01" and 1 <= int(r["steps"]) <= 50
        assert (float(r["ext_return"]) == 10) == (r["success"] == "1")
    for col in ("wall_s", "env_steps"):
        v = [float(r[col]) for r in rows]
        assert v == sorted(v)
    ev = list(csv.DictReader((out / "eval.csv").open()))
    assert ev and all(math.isfinite(float(x)) for e in ev for x in e.values())
    h = json.loads((out / "held_out.json").read_text())
    assert h["seed"] == evaluate.HELD_OUT_SEED and h["episodes"] == 16
    for k in ("success_rate", "topple_rate", "parked_rate"):
        assert 0 <= h[k] <= 1 and 0 <= h["noisy"][k] <= 1
    c = json.loads((out / "config.json").read_text())
    assert c["algo"] == algo and c["obs_mode"] == obs_mode and c["scene"] == SCENE
    assert c["policy"] == ("MlpPolicy" if obs_mode == "state" else "CnnPolicy")
    assert c["versions"]["stable-baselines3"] and c["versions"]["torch"] and c["command"]
    s = json.loads((out / "summary.json").read_text())
    assert s["episodes"] == len(rows) and s["env_steps"] >= int(rows[-1]["env_steps"])
    assert (out / "policy.zip").is_file() and (out / "scene.toml").is_file()
    assert not (out / "checkpoint").exists() and not (out / "lock").exists()
    return rows


def held_out_again(out: Path, algo: str, obs_mode: str) -> None:
    """policy.zip, loaded alone, is the policy held_out.json evaluated."""
    if algo == "sac":
        from stable_baselines3.sac.policies import Actor as cls
    else:
        from stable_baselines3.common.policies import ActorCriticPolicy as cls
    pi = cls.load(str(out / "policy.zip"), device="cpu")
    h = evaluate.held_out(lambda o, e: pi.predict(o, deterministic=True)[0], 16, scene=SCENE,
                          obs_mode=obs_mode)
    assert h == json.loads((out / "held_out.json").read_text())


@pytest.mark.parametrize("algo, args", [
    ("sac", ["--env-steps", "400"]),
    ("ppo", ["--env-steps", "512", "--set", "n_steps=32"]),
])
def test_train_state(tmp_path, algo, args):
    need_sb3()
    out = tmp_path / algo
    train(out, "--algo", algo, "--obs-mode", "state", "--seed", "3", *args)
    check_run(out, algo, "state")
    c = json.loads((out / "config.json").read_text())
    if algo == "sac":
        assert c["hyperparameters"]["gradient_steps"] == -1
        assert c["hyperparameters"]["learning_rate"] == 3e-4  # SB3's default
    else:
        assert c["hyperparameters"]["n_steps"] == 32 and c["changed_from_defaults"]["n_steps"] == "--set"
        assert c["hyperparameters"]["n_epochs"] == 10  # SB3's default
    held_out_again(out, algo, "state")
    # A finished run is not trained again.
    assert "nothing to do" in train(out, "--algo", algo, "--obs-mode", "state", "--seed", "3",
                                    *args).stdout


def test_train_resumes_from_its_checkpoint(tmp_path):
    need_sb3()
    out = tmp_path / "sac"
    args = ["--algo", "sac", "--seed", "4", "--env-steps", "400", "--checkpoint-every", "200"]
    p = train(out, *args, "--halt-after-checkpoint", "200", check=False)
    assert p.returncode == 3, p.stdout + p.stderr
    state = json.loads((out / "checkpoint" / "state.json").read_text())
    assert state["env_steps"] == 200 and (out / "checkpoint" / "replay_buffer.npz").is_file()
    # Rows logged after the checkpoint (as by a killed run) are dropped and logged again.
    assert "resuming at 200 env steps" in train(out, *args).stdout
    rows = check_run(out, "sac", "state")
    kept = [r for r in rows if int(r["env_steps"]) <= 200]
    assert len(kept) == state["episodes"]
    s = json.loads((out / "summary.json").read_text())
    assert s["resumes"] == 1 and s["env_steps"] == 400
    c = json.loads((out / "config.json").read_text())
    assert len(c["commands"]) == 2
    # Another run's folder is refused.
    p = train(out, "--algo", "sac", "--seed", "5", "--env-steps", "400", check=False)
    assert p.returncode != 0 and "holds another run" in p.stderr


def test_train_killed_in_the_held_out_evaluation_does_not_train_again(tmp_path):
    need_sb3()
    out = tmp_path / "sac"
    args = ["--algo", "sac", "--seed", "4", "--env-steps", "200", "--checkpoint-every", "0"]
    p = train(out, *args, "--halt-before-held-out", check=False)
    assert p.returncode == 3, p.stdout + p.stderr
    state = json.loads((out / "checkpoint" / "state.json").read_text())
    assert state["env_steps"] == 200 and not (out / "summary.json").exists()
    metrics = (out / "metrics.csv").read_text()
    assert "resuming at 200 env steps" in train(out, *args).stdout
    assert (out / "metrics.csv").read_text() == metrics  # no step trained again
    check_run(out, "sac", "state")


def load_train_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("baselines_train", TRAIN)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("steps", [40 * 4, 130 * 4])  # the buffer (400) part filled; wrapped
def test_replay_buffer_checkpoint_round_trip(tmp_path, steps):
    """train.py's compact replay buffer: loaded into a fresh model, every array, the write
    position and ``full`` are those of the buffer saved; a buffer of another size is refused."""
    need_sb3()
    from stable_baselines3 import SAC

    import lagrasp.sb3 as lsb3

    t = load_train_module()
    venv = lsb3.make_vec_env(4, seed=6, scene=SCENE, device="cpu", threads=1, obs_mode="state")
    model = SAC("MlpPolicy", venv, learning_starts=10**6, buffer_size=400, seed=6, device="cpu")
    model.learn(total_timesteps=steps)
    rb = model.replay_buffer
    assert rb.full == (steps > 400)
    t.save_buffer(rb, tmp_path / "rb.npz")
    fresh = SAC("MlpPolicy", venv, buffer_size=400, seed=7, device="cpu").replay_buffer
    t.load_buffer(fresh, tmp_path / "rb.npz")
    assert (fresh.pos, fresh.full) == (rb.pos, rb.full)
    for k in t.BUFFER_ARRAYS:
        assert np.array_equal(getattr(fresh, k), getattr(rb, k)), k
    other = SAC("MlpPolicy", venv, buffer_size=800, seed=7, device="cpu").replay_buffer
    with pytest.raises(SystemExit, match="100 rows x 4 envs"):
        t.load_buffer(other, tmp_path / "rb.npz")


def test_train_stops_on_sigterm_with_a_checkpoint_and_resumes(tmp_path):
    """SIGTERM: the run writes a checkpoint at the next update and exits with status 3; the same
    command resumes from it."""
    need_sb3()
    import signal
    import time

    out = tmp_path / "sac"
    cmd = [sys.executable, str(TRAIN), "--out", str(out), "--algo", "sac", "--seed", "8",
           "--env-steps", "640", "--checkpoint-every", "0", "--eval-every", "0",
           "--held-out-episodes", "16", "--print-every", "0.2"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for line in p.stdout:
        if "env steps " in line:  # training has started
            break
    time.sleep(0.5)
    p.send_signal(signal.SIGTERM)
    rest = p.stdout.read()
    assert p.wait(timeout=120) == 3, rest
    state = json.loads((out / "checkpoint" / "state.json").read_text())
    assert 0 < state["env_steps"] < 640 and "halted (SIGTERM) after the checkpoint at" in rest
    rows = (out / "metrics.csv").read_text().splitlines()[1:]
    assert len(rows) >= state["episodes"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"resuming at {state['env_steps']} env steps" in r.stdout
    s = json.loads((out / "summary.json").read_text())
    assert s["resumes"] == 1 and s["env_steps"] == 640


def test_train_rgb_smoke(tmp_path):
    need_sb3()
    import lagrasp.sb3 as lsb3
    import torch

    space = GraspVectorEnv(1, device="cpu").single_observation_space
    cnn = lsb3.GraspCNN(space)
    assert cnn(torch.zeros((2, *space.shape))).shape == (2, 512)
    out = tmp_path / "sac-rgb"
    train(out, "--algo", "sac", "--obs-mode", "rgb", "--seed", "3", "--env-steps", "160",
          "--set", "batch_size=16", "--set", "learning_starts=96")
    check_run(out, "sac", "rgb")
    c = json.loads((out / "config.json").read_text())
    assert c["hyperparameters"]["policy_kwargs"]["features_extractor_class"] == "lagrasp.sb3.GraspCNN"
    held_out_again(out, "sac", "rgb")


# -- carry.sh -----------------------------------------------------------------------------------


def test_carry_moves_unfinished_runs_through_a_branch_and_keeps_newer_ones(tmp_path):
    """carry.sh save puts the unfinished folders (checkpoint, no summary.json) alone into one
    parentless commit on its branch, replaced at the next save; restore brings them back, but
    keeps a local folder with a newer checkpoint or a finished one. Needs git only."""
    carry = ROOT / "python" / "baselines" / "carry.sh"
    env = dict(os.environ, GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t",
               GIT_COMMITTER_EMAIL="t@t")
    repo = tmp_path / "repo"
    repo.mkdir()

    def sh(*args, check=True):
        p = subprocess.run(args, cwd=repo, env=env, capture_output=True, text=True, timeout=60)
        assert not check or p.returncode == 0, p.stdout + p.stderr
        return p

    sh("git", "init", "-q")
    (repo / ".gitignore").write_text("runs/\n")
    sh("git", "add", ".gitignore")
    sh("git", "commit", "-q", "-m", "main")
    main_head = sh("git", "rev-parse", "HEAD").stdout

    def run(name, steps, finished=False):
        d = repo / "runs" / "baselines" / name
        (d / "checkpoint").mkdir(parents=True, exist_ok=True)
        (d / "checkpoint" / "state.json").write_text(json.dumps({"env_steps": steps}))
        (d / "checkpoint" / "model.zip").write_bytes(os.urandom(1000))
        (d / "metrics.csv").write_text(f"rows of {steps}\n")
        if finished:
            (d / "summary.json").write_text("{}")
        return d

    run("a", 200)
    run("b", 300)
    run("done", 500, finished=True)
    assert "a@200 b@300" in sh(str(carry), "save").stdout
    first = sh("git", "rev-parse", "baselines-wip").stdout
    files = sh("git", "ls-tree", "-r", "--name-only", "baselines-wip").stdout.split()
    assert sorted(files) == sorted(f"runs/baselines/{n}/{f}" for n in "ab"
                                   for f in ("checkpoint/model.zip", "checkpoint/state.json",
                                             "metrics.csv"))
    assert sh("git", "rev-list", "--count", "baselines-wip").stdout.strip() == "1"
    assert sh("git", "rev-parse", "HEAD").stdout == main_head
    assert sh("git", "status", "--porcelain").stdout == ""  # main's index is untouched

    a_model = (repo / "runs/baselines/a/checkpoint/model.zip").read_bytes()
    run("a", 400)  # a goes on here; b is lost with the machine
    shutil.rmtree(repo / "runs/baselines/b")
    p = sh(str(carry), "restore").stdout
    assert "a has a checkpoint at 400 env steps here (carried: 200); kept" in p
    assert "runs/baselines/b restored at 300 env steps" in p
    a_state = repo / "runs/baselines/a/checkpoint/state.json"
    assert json.loads(a_state.read_text())["env_steps"] == 400
    assert (repo / "runs/baselines/b/metrics.csv").read_text() == "rows of 300\n"
    shutil.rmtree(repo / "runs")
    assert "restored at 200" in sh(str(carry), "restore").stdout
    assert (repo / "runs/baselines/a/checkpoint/model.zip").read_bytes() == a_model

    # A new save replaces the branch's one commit.
    run("a", 600)
    sh(str(carry), "save")
    assert sh("git", "rev-list", "--count", "baselines-wip").stdout.strip() == "1"
    assert sh("git", "rev-parse", "baselines-wip").stdout != first
