"""GraspVectorEnv against the Rust VecEnv (``lagrasp rollout``), Gymnasium's contract, and bad input,
in both observation modes (``obs_mode="rgb"`` and ``"state"``).

The bit-for-bit test needs the ``lagrasp`` binary: ``$LAGRASP_BIN``, else ``target/release/lagrasp``
of this repository (``cargo build --release``). It fails, not skips, without one.
"""

from __future__ import annotations

import os
import subprocess
import tomllib
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import lagrasp
from lagrasp import GraspVectorEnv

ROOT = Path(__file__).resolve().parents[2]
FRAME = 3 * 32 * 64


def lagrasp_bin() -> str:
    path = os.environ.get("LAGRASP_BIN") or str(ROOT / "target" / "release" / "lagrasp")
    assert Path(path).is_file(), f"no lagrasp binary at {path}: run `cargo build --release`"
    return path


def mixed_actions(env: GraspVectorEnv, t: int, rng: np.random.Generator) -> np.ndarray:
    """Env 0 and 1: the scripted oracle (successes); env 2: the oracle under sigma = 0.35
    noise (misses, topples); the rest: uniform random actions."""
    a = rng.uniform(-1, 1, (env.num_envs, 2)).astype(np.float32)
    oracle = env.scripted_actions()
    a[:2] = oracle[:2]
    a[2] = np.clip(oracle[2] + 0.35 * rng.standard_normal(2), -1, 1)
    if t % 37 == 5:
        a[3] = [3.0, -7.5]  # out of range: clipped on both sides alike
    return a


def test_spaces_and_metadata():
    env = GraspVectorEnv(3, seed=1, device="cpu", threads=1)
    assert isinstance(env, gymnasium.vector.VectorEnv)
    assert env.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert env.single_observation_space == gymnasium.spaces.Box(0, 255, (3, 32, 64), np.uint8)
    assert env.single_action_space == gymnasium.spaces.Box(-1, 1, (2,), np.float32)
    assert env.observation_space.shape == (3, 3, 32, 64)
    assert env.action_space.shape == (3, 2)
    obs, info = env.reset()
    assert obs.shape == (3, 3, 32, 64) and obs.dtype == np.uint8
    assert env.observation_space.contains(obs)
    obs, rew, term, trunc, info = env.step(env.action_space.sample())
    assert rew.shape == (3,) and term.dtype == np.bool_ and trunc.dtype == np.bool_
    assert info["success"].shape == (3,) and info["toppled"].dtype == np.bool_
    assert env.max_steps == 50 and env.device == "cpu"
    env.close()


def record_python(env: GraspVectorEnv, steps: int):
    """Steps ``env`` under :func:`mixed_actions` (seeded) and returns what ``lagrasp rollout``
    writes: actions ``(steps, N, 2)``, obs ``(steps + 1, N, *obs)``, final obs ``(steps, N, *obs)``
    (zeros where no episode ended), rewards ``(steps, N)`` and flags ``(steps, N, 4)``; every
    observation and final observation is checked to lie in the env's observation space."""
    obs, _ = env.reset()
    rng = np.random.default_rng(7)
    one = env.single_observation_space
    got_obs, got_fin = [obs], np.zeros((steps, *obs.shape), obs.dtype)
    got_rew, got_flags, acts = [], [], []
    for t in range(steps):
        assert env.observation_space.contains(obs), (t, obs)
        a = mixed_actions(env, t, rng)
        acts.append(a)
        obs, rew, term, trunc, info = env.step(a)
        got_obs.append(obs)
        got_rew.append(rew)
        got_flags.append(np.stack([term, trunc, info["success"], info["toppled"]], axis=1))
        if "final_obs" in info:
            for i in np.flatnonzero(info["_final_obs"]):
                assert one.contains(info["final_obs"][i]), (t, i, info["final_obs"][i])
                got_fin[t, i] = info["final_obs"][i]
    return np.stack(acts), np.stack(got_obs), got_fin, np.stack(got_rew), np.stack(got_flags)


def rust_rollout(tmp_path: Path, n: int, seed: int, acts: np.ndarray, mode_args=()):
    """``lagrasp rollout`` on ``acts`` (as :func:`record_python` returns them) into
    ``tmp_path/rust``; returns its obs, final obs, rewards and flags, shaped as
    :func:`record_python`'s, and its JSON summary. ``mode_args``: ``--obs-mode state ...``."""
    steps = acts.shape[0]
    acts.astype("<f4").tofile(tmp_path / "actions.f32")
    out = tmp_path / "rust"
    summary = subprocess.run(
        [lagrasp_bin(), "rollout", "--envs", str(n), "--seed", str(seed), "--threads", "1",
         "--device", "cpu", "--actions", str(tmp_path / "actions.f32"), "--out", str(out),
         *mode_args],
        check=True, capture_output=True, text=True,
    ).stdout
    if "state" in mode_args:
        read = lambda name: np.fromfile(out / f"{name}.f32", "<f4").reshape(-1, n, 16)
        assert not (out / "obs.u8").exists()
    else:
        read = lambda name: np.fromfile(out / f"{name}.u8", np.uint8).reshape(-1, n, 3, 32, 64)
    want_obs, want_fin = read("obs"), read("final_obs")
    assert want_obs.shape[0] == steps + 1 and want_fin.shape[0] == steps
    want_rew = np.fromfile(out / "reward.f32", "<f4").reshape(steps, n)
    want_flags = np.fromfile(out / "flags.u8", np.uint8).reshape(steps, n, 4).astype(bool)
    return want_obs, want_fin, want_rew, want_flags, summary


def assert_bit_equal(got, want):
    """``record_python``'s arrays equal ``rust_rollout``'s bit for bit (and every kind of ending
    occurs, so the flags and final observations are tested, not only zeros)."""
    _, got_obs, got_fin, got_rew, got_flags = got
    want_obs, want_fin, want_rew, want_flags, summary = want
    term, trunc, succ, topp = (got_flags[..., k] for k in range(4))
    assert succ.sum() >= 3 and topp.sum() >= 1 and trunc.sum() >= 3, summary
    assert not (term & trunc).any() and ((succ | topp) == term).all()
    assert got_obs.dtype == want_obs.dtype
    # As bytes: a float state that differs only in its sign bit (or a NaN) is a difference.
    assert got_obs.tobytes() == want_obs.tobytes()
    assert got_fin.tobytes() == want_fin.tobytes()
    assert np.array_equal(got_rew, want_rew.astype(np.float64))
    assert np.array_equal(got_flags, want_flags)
    assert set(np.unique(got_rew)) <= {-10.0, 0.0, 10.0}


def test_equal_to_the_rust_vecenv_bit_for_bit(tmp_path):
    n, steps, seed = 5, 200, 11
    env = GraspVectorEnv(n, seed=seed, device="cpu", threads=2)
    got = record_python(env, steps)
    assert_bit_equal(got, rust_rollout(tmp_path, n, seed, got[0]))


@pytest.mark.parametrize("state_time", [True, False])
def test_state_mode_equal_to_rollout_obs_mode_state_bit_for_bit(tmp_path, state_time):
    n, steps, seed = 5, 200, 11
    env = GraspVectorEnv(n, seed=seed, device="cpu", threads=2, obs_mode="state",
                         state_time=state_time)
    got = record_python(env, steps)
    assert got[1].dtype == np.float32 and got[1].shape == (steps + 1, n, 16)
    args = ("--obs-mode", "state", "--state-time", str(state_time).lower())
    assert_bit_equal(got, rust_rollout(tmp_path, n, seed, got[0], args))
    # Entry 7 is t / T with the time, 0 without; the unused entries are 0.
    assert (got[1][..., 7] > 0).any() == state_time
    assert (got[1][..., 8:] == 0).all()
    # The same physics as the rgb mode (the state mode only observes differently).
    rgb = record_python(GraspVectorEnv(n, seed=seed, device="cpu", threads=2), steps)
    assert np.array_equal(rgb[0], got[0]) and np.array_equal(rgb[3], got[3])
    assert np.array_equal(rgb[4], got[4])


def test_state_mode_spaces_and_layout():
    env = GraspVectorEnv(4, scene="nico_grasp_calibrated", seed=1, device="cpu", threads=1,
                         obs_mode="state")
    assert env.obs_mode == "state" and env.state_time is True
    space = env.single_observation_space
    assert space == lagrasp.state_space(True) and space.shape == lagrasp.STATE_SHAPE == (16,)
    assert space.dtype == np.float32 and (space.low == 0).all()
    assert np.isinf(space.high[[0, 1, 2, 3, 4, 6]]).all()
    assert space.high[5] == 1 and space.high[7] == 1 and (space.high[8:] == 0).all()
    assert lagrasp.state_space(False).high[7] == 0
    assert env.observation_space.shape == (4, 16) and env.action_space.shape == (4, 2)
    sc = tomllib.loads(env.scene_toml)
    (lo, hi), tilt = sc["arm"]["limits_deg"], sc["task"]["topple_tilt_deg"]
    obs, _ = env.reset()
    assert obs.shape == (4, 16) and obs.dtype == np.float32 and env.observation_space.contains(obs)
    rng = np.random.default_rng(5)
    for t in range(40):
        # The layout of src/sim/state.rs against the privileged state it scales.
        p = env.privileged()
        unit = lambda deg: np.maximum((deg - lo) / (hi - lo), 0)
        np.testing.assert_allclose(obs[:, 0], unit(p["shoulder_deg"]), atol=1e-5)
        np.testing.assert_allclose(obs[:, 1], unit(p["shoulder_target_deg"]), atol=1e-5)
        np.testing.assert_allclose(obs[:, 2], unit(p["glass_deg"]), atol=1e-5)
        np.testing.assert_allclose(obs[:, 4], p["glass_tilt_deg"] / tilt, atol=1e-5)
        assert set(np.unique(obs[:, 5])) <= {0.0, 1.0}
        obs, *_ = env.step(mixed_actions(env, t, rng))
        assert env.observation_space.contains(obs)


def test_state_mode_renders_nothing_and_opens_no_gpu():
    # device="gpu" without a software adapter fails in rgb mode wherever there is no hardware
    # GPU; the state mode renders nothing, so it does not open one.
    env = GraspVectorEnv(2, seed=3, device="gpu", threads=1, obs_mode="state")
    assert env.device == "cpu"
    assert env.reset()[0].shape == (2, 16)
    assert "obs_mode='state'" in repr(env)


def test_state_mode_final_obs_is_the_ended_state():
    env = GraspVectorEnv(2, seed=3, device="cpu", threads=1, obs_mode="state")
    env.reset()
    hold = np.tile(np.array([0.0, -1.0], np.float32), (2, 1))
    T = env.max_steps
    for t in range(T - 1):
        prev, _, term, trunc, info = env.step(hold)
        assert not (term | trunc).any() and "final_obs" not in info
        assert np.allclose(prev[:, 7], (t + 1) / T)
    obs, _, term, trunc, info = env.step(hold)
    assert trunc.all() and info["_final_obs"].all()
    for i in range(2):
        fin = info["final_obs"][i]
        assert fin.shape == (16,) and fin.dtype == np.float32
        assert fin[7] == 1.0 and obs[i, 7] == 0.0  # t = T, then the next episode's t = 0
        # Holding still, the ended state is the one before it but for the time, and the next
        # episode's first state has a new glass placement.
        np.testing.assert_allclose(fin[:7], prev[i, :7], atol=1e-3)
        assert fin[2] != obs[i, 2]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(obs_mode="pixels"), "obs_mode must be one of rgb, state; got 'pixels'"),
        (dict(obs_mode="RGB"), "obs_mode must be one of rgb, state; got 'RGB'"),
        (dict(obs_mode=None), "obs_mode must be one of rgb, state; got None"),
        (dict(obs_mode="state", state_time="yes"), "state_time must be a bool, got 'yes'"),
        (dict(obs_mode="state", state_time=1), "state_time must be a bool, got 1"),
    ],
)
def test_bad_obs_mode_is_refused_by_name(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GraspVectorEnv(1, device="cpu", **kwargs)
    # The extension refuses it too, by the same name, for a caller that bypasses the wrapper.
    mode = kwargs["obs_mode"]
    if isinstance(mode, str) and mode not in ("rgb", "state"):
        with pytest.raises(ValueError, match=f"obs_mode must be `rgb` or `state`, got `{mode}`"):
            lagrasp._native.NativeVecEnv(1, None, 0, "cpu", 1, False, mode)


def test_same_step_autoreset_and_final_info():
    env = GraspVectorEnv(2, seed=3, device="cpu", threads=1)
    obs0, _ = env.reset()
    hold = np.tile(np.array([0.0, -1.0], np.float32), (2, 1))
    for _ in range(env.max_steps - 1):
        prev, _, term, trunc, info = env.step(hold)
        assert not (term | trunc).any() and "final_obs" not in info
    obs, _, term, trunc, info = env.step(hold)
    assert trunc.all() and not term.any()
    assert info["_final_obs"].all() and info["final_obs"].dtype == object
    assert info["final_obs"][0].shape == (3, 32, 64)
    assert info["_final_info"].all() and not info["final_info"]["success"].any()
    # Holding still, the frame it ended in is the one before it (to a few pixels of settling);
    # the returned observation is the next episode's first, with a new glass placement.
    diff = lambda a, b: int((a != b).sum())
    for i in range(2):
        assert diff(info["final_obs"][i], prev[i]) < 30
        assert diff(info["final_obs"][i], obs[i]) > diff(info["final_obs"][i], prev[i])
    # One step later, the new episodes go on.
    _, _, term, trunc, info = env.step(hold)
    assert not (term | trunc).any() and "final_obs" not in info


def test_seeded_reset_replays_and_threads_do_not_matter():
    def run(threads, reset_seed):
        env = GraspVectorEnv(4, seed=99, device="cpu", threads=threads)
        obs, _ = env.reset(seed=reset_seed)
        rng = np.random.default_rng(0)
        frames = [obs]
        for t in range(60):
            frames.append(env.step(mixed_actions(env, t, rng))[0])
        return np.stack(frames)

    a = run(1, 5)
    assert np.array_equal(a, run(2, 5))
    assert not np.array_equal(a, run(1, 6))
    env = GraspVectorEnv(4, seed=5, device="cpu", threads=1)
    assert np.array_equal(env.reset()[0], a[0])


def test_random_and_gymnasium_wrappers_run():
    env = gymnasium.wrappers.vector.RecordEpisodeStatistics(
        GraspVectorEnv(3, seed=2, device="cpu", threads=1)
    )
    env.reset(seed=4)
    episodes = 0
    for _ in range(60):
        _, _, term, trunc, info = env.step(env.action_space.sample())
        if "episode" in info:
            episodes += int(info["_episode"].sum())
            assert (info["episode"]["l"][info["_episode"]] <= 50).all()
    assert episodes >= 3


@pytest.mark.parametrize(
    "actions, match",
    [
        (np.zeros((2, 2), np.float32), r"shape \(3, 2\)"),
        (np.zeros((3,), np.float32), r"shape \(3, 2\)"),
        (np.zeros((3, 3), np.float32), r"shape \(3, 2\)"),
        (np.zeros((3, 2), np.int64), "float array"),
        (np.array([[0, 0], [np.nan, 0], [0, 0]], np.float32), r"finite; environment\(s\) \[1\]"),
        (np.array([[0, 0], [0, 0], [0, np.inf]], np.float64), r"finite; environment\(s\) \[2\]"),
        ([["a", "b"]] * 3, "float array"),
    ],
)
def test_bad_actions_are_value_errors(actions, match):
    env = GraspVectorEnv(3, seed=1, device="cpu", threads=1)
    obs0, _ = env.reset()
    with pytest.raises(ValueError, match=match):
        env.step(actions)
    # Nothing stepped: the next good step is the first.
    obs, *_ = env.step(np.zeros((3, 2), np.float32))
    fresh = GraspVectorEnv(3, seed=1, device="cpu", threads=1)
    fresh.reset()
    assert np.array_equal(obs, fresh.step(np.zeros((3, 2), np.float32))[0])


def test_float64_actions_are_the_float32_ones():
    a = np.random.default_rng(3).uniform(-1, 1, (30, 2, 2))
    def run(dtype):
        env = GraspVectorEnv(2, seed=8, device="cpu", threads=1)
        env.reset()
        return np.stack([env.step(x.astype(dtype))[0] for x in a.astype(np.float32)])
    assert np.array_equal(run(np.float32), run(np.float64))


def test_bad_arguments_are_value_errors(tmp_path):
    with pytest.raises(ValueError, match="num_envs must be at least 1"):
        GraspVectorEnv(0)
    with pytest.raises(ValueError, match="num_envs must be an int"):
        GraspVectorEnv(2.5)
    with pytest.raises(ValueError, match="device must be one of"):
        GraspVectorEnv(1, device="tpu")
    with pytest.raises(ValueError, match="seed must be"):
        GraspVectorEnv(1, seed=-1)
    with pytest.raises(ValueError, match="seed must be"):
        GraspVectorEnv(1, device="cpu").reset(seed=[1, 2])
    with pytest.raises(ValueError, match="nope.toml.*no such file.*nico_grasp_calibrated"):
        GraspVectorEnv(1, scene=tmp_path / "nope.toml", device="cpu")
    scene = ROOT / "scenes" / "nico_grasp.toml"
    bad = tmp_path / "bad.toml"
    bad.write_text(scene.read_text().replace("radius = 0.03", "radius = -1.0", 1))
    with pytest.raises(ValueError, match=r"bad\.toml.*glass\.radius.*\[0\.005, 0\.2\]"):
        GraspVectorEnv(1, scene=bad, device="cpu")
    broken = tmp_path / "broken.toml"
    broken.write_text("[glass\nradius = 1")
    with pytest.raises(ValueError, match="broken.toml"):
        GraspVectorEnv(1, scene=str(broken), device="cpu")


def test_scenes_by_name_and_by_file(tmp_path):
    assert "nico_grasp_calibrated" in lagrasp.embedded_scenes()
    by_name = GraspVectorEnv(2, scene="nico_grasp_calibrated", seed=4, device="cpu", threads=1)
    f = tmp_path / "s.toml"
    f.write_text(by_name.scene_toml)
    by_file = GraspVectorEnv(2, scene=f, seed=4, device="cpu", threads=1)
    assert np.array_equal(by_name.reset()[0], by_file.reset()[0])
    default = GraspVectorEnv(2, seed=4, device="cpu", threads=1)
    assert default.scene_toml != by_name.scene_toml


def test_scripted_oracle_grasps():
    env = GraspVectorEnv(8, seed=21, device="cpu", threads=2)
    env.reset()
    successes = episodes = 0
    while episodes < 16:
        _, _, term, trunc, info = env.step(env.scripted_actions())
        episodes += int((term | trunc).sum())
        successes += int(info["success"].sum())
    assert successes >= 10, f"{successes} of {episodes}"


def test_the_gpu_renderer_equals_lagrasp_rollout_on_gpu(tmp_path):
    """The GPU path (lavapipe in CI) through Python equals the same path in Rust; skipped only
    where no adapter exists and CI is not set."""
    try:
        env = GraspVectorEnv(3, seed=2, device="gpu", threads=1, allow_software_adapter=True)
    except RuntimeError as e:
        if os.environ.get("CI"):
            raise
        pytest.skip(f"no GPU adapter: {e}")
    assert env.device.startswith("gpu")
    cpu = GraspVectorEnv(3, seed=2, device="cpu", threads=1)
    rng = np.random.default_rng(1)
    acts = rng.uniform(-1, 1, (20, 3, 2)).astype(np.float32)
    frames = [env.reset()[0]]
    cpu_first = cpu.reset()[0]
    frames += [env.step(a)[0] for a in acts]
    acts.astype("<f4").tofile(tmp_path / "a.f32")
    subprocess.run(
        [lagrasp_bin(), "rollout", "--envs", "3", "--seed", "2", "--threads", "1", "--device",
         "gpu", "--allow-software-adapter", "--actions", str(tmp_path / "a.f32"), "--out",
         str(tmp_path / "r")],
        check=True, capture_output=True,
    )
    want = np.fromfile(tmp_path / "r" / "obs.u8", np.uint8).reshape(21, 3, 3, 32, 64)
    assert np.array_equal(np.stack(frames), want)
    # And it draws what the CPU twin draws (tests/gpu.rs's tolerance: a value within 8/255).
    d = np.abs(frames[0].astype(int) - cpu_first.astype(int))
    assert d.max() <= 8 and (d > 1).mean() <= 0.005
