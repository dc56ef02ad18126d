"""SMAX (jaxmarl) as a batched team VecEnv: the same transitions as jaxmarl's own env, and the SB3 idioms.

One small map, compiled once for the module (the first JIT takes 10-20 s). Skipped where the
``smax`` extra is not installed, except the test of the message that says to install it.
"""

from __future__ import annotations

import json
import re
import sys

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_emix import EMIX
from sb3_emix.envs import SMAXVecEnv, smax
from sb3_emix.envs.smax import draw_battle
from sb3_emix.zoo.record import record

N_ENVS = 2
SMALL = dict(
    learning_starts=2,
    batch_size=2,
    target_update_interval=4,
    exploration_steps=200,
    device="cpu",
    policy_kwargs=dict(agent_hidden_dim=16, mixer_embed_dim=8, hypernet_dim=16, surprise_hidden_dim=16),
)


@pytest.fixture(scope="module")
def env():
    pytest.importorskip("jaxmarl")
    return smax("3m", n_envs=N_ENVS)


def test_without_the_extra_smax_says_which_extra_to_install(monkeypatch):
    for name in [m for m in sys.modules if m == "jaxmarl" or m.startswith("jaxmarl.")] + ["jaxmarl"]:
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError, match=r'pip install -e "\.\[smax\]"'):
        smax("3m")


def test_an_unknown_map_is_named_with_the_maps_there_are():
    pytest.importorskip("jaxmarl")
    with pytest.raises(ValueError, match=r"Unknown SMAX map '4m'.*3m.*5m_vs_6m"):
        SMAXVecEnv("4m")


def _team_view(jax_env, obs: dict, state, scale: np.ndarray) -> dict[str, np.ndarray]:
    agents = jax_env.agents
    avail = jax_env.get_avail_actions(state)
    return {
        "obs": np.stack([np.asarray(obs[a]) for a in agents]),
        "state": np.maximum(np.asarray(obs["world_state"]) * scale, np.float32(0)),
        "action_mask": np.stack([np.asarray(avail[a]) for a in agents]).astype(np.int8),
        "alive": np.asarray(state.state.unit_alive[: jax_env.num_allies]).astype(np.int8),
    }


def test_the_world_state_is_scaled_into_zero_one_as_smac_scales_its_state(env):
    inner: SMAXVecEnv = env.venv
    game = inner.smax._env
    per_unit = len(game.own_features)
    scale = inner.state_scale
    # 3m: 6 units of 10 features, then 6 teams and 6 type numbers.
    assert scale.shape == (6 * per_unit + 12,)
    assert scale[1] == scale[2] == np.float32(1 / 32) and scale[per_unit + 1] == np.float32(1 / 32)
    assert scale[3] == np.float32(1 / max(game.unit_type_weapon_cooldowns))
    np.testing.assert_array_equal(scale[-12:-6], 1.0)
    np.testing.assert_allclose(scale[-6:], 1 / 5)
    env.seed(3)
    obs = env.reset()
    rng = np.random.default_rng(3)
    low, high = np.inf, -np.inf
    for _ in range(80):
        mask = obs["action_mask"].astype(bool)
        obs, *_ = env.step(np.array([[rng.choice(np.flatnonzero(m)) for m in copy] for copy in mask]))
        low, high = min(low, obs["state"].min()), max(high, obs["state"].max())
    assert low == 0.0 and 0.9 < high <= 1.1


def test_one_copy_of_the_batched_env_steps_as_jaxmarls_own_env_with_the_same_keys(env):
    import jax

    inner: SMAXVecEnv = env.venv
    jax_env = inner.smax
    env.seed(7)
    obs = env.reset()
    # The documented key schedule (SMAXVecEnv): split the env's key, then one key per copy.
    key = jax.random.PRNGKey(7)
    key, sub = jax.random.split(key)
    own_obs, state = jax_env.reset(jax.random.split(sub, N_ENVS)[0])
    rng = np.random.default_rng(0)
    ends = 0
    for step in range(60):
        expected = _team_view(jax_env, own_obs, state, inner.state_scale)
        for name, value in expected.items():
            np.testing.assert_allclose(obs[name][0], value, rtol=0, atol=0, err_msg=f"{name} at step {step}")
        mask = obs["action_mask"].astype(bool)
        actions = np.array([[rng.choice(np.flatnonzero(m)) for m in copy] for copy in mask])
        obs, rewards, dones, infos = env.step(actions)
        key, sub = jax.random.split(key)
        own_obs, state, own_rewards, own_dones, _ = jax_env.step(
            jax.random.split(sub, N_ENVS)[0], state, dict(zip(jax_env.agents, actions[0].tolist()))
        )
        assert rewards[0] == pytest.approx(float(own_rewards[jax_env.agents[0]]) * inner.reward_scale, abs=1e-6)
        assert dones[0] == bool(own_dones["__all__"])
        ends += int(dones[0])
    assert ends >= 2  # random actions lose a battle in 13-21 steps: episode ends were crossed


def test_episode_ends_say_terminated_or_truncated_and_won(env):
    env.seed(1)
    obs = env.reset()
    rng = np.random.default_rng(1)
    ended = []
    while len(ended) < 3:
        mask = obs["action_mask"].astype(bool)
        actions = np.array([[rng.choice(np.flatnonzero(m)) for m in copy] for copy in mask])
        obs, _, dones, infos = env.step(actions)
        ended += [infos[i] for i in np.flatnonzero(dones)]
    for info in ended:
        assert info["terminated"] and not info["TimeLimit.truncated"] and info["won"] in (True, False)
        assert "episode" in info and not info["terminal_observation"]["alive"].any()
    short = smax("3m", n_envs=1, max_steps=3)
    short.reset()
    assert short.get_attr("max_episode_steps")[0] == 4  # SMAX checks the limit before counting the step
    for step in range(4):
        _, _, dones, infos = short.step(np.full((1, 3), 4))  # everyone stops: nobody dies in 4 steps
        assert dones[0] == (step == 3)
    assert dones[0] and infos[0]["TimeLimit.truncated"] and not infos[0]["terminated"] and not infos[0]["won"]
    assert infos[0]["terminal_observation"]["alive"].all()


def test_an_action_outside_the_mask_is_refused(env):
    obs = env.reset()
    assert not obs["action_mask"][0, 1, 7]  # no enemy in range at the start
    actions = np.full((N_ENVS, 3), 4)
    actions[0, 1] = 7
    with pytest.raises(ValueError, match="Agent 1 of env copy 0 took action 7, which its action mask"):
        env.step(actions)


def test_emix_learns_predicts_saves_loads_and_evaluates_on_smax(env, tmp_path):
    model = EMIX("MlpPolicy", env, seed=0, **SMALL)
    model.learn(300)
    assert model._n_updates > 0 and model.replay_buffer.size() >= 2
    obs = env.reset()
    actions, state = model.predict(obs, deterministic=True)
    assert actions.shape == (N_ENVS, 3) and np.take_along_axis(obs["action_mask"], actions[..., None], -1).all()
    model.save(tmp_path / "m.zip")
    loaded = EMIX.load(tmp_path / "m.zip", env=env, device="cpu")
    for key, value in model.policy.state_dict().items():
        assert th.equal(value, loaded.policy.state_dict()[key]), key
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], actions)
    mean, _ = evaluate_policy(loaded, env, n_eval_episodes=2)
    assert 0 <= mean <= 20


def test_a_battle_frame_shows_the_live_units_where_they_stand():
    positions = np.array([[8.0, 8.0], [24.0, 24.0], [16.0, 16.0]])
    frame = draw_battle(
        positions,
        alive=np.array([True, True, False]),
        ally=np.array([True, False, False]),
        radius=np.full(3, 1.0),
        health=np.array([1.0, 0.5, 1.0]),
        map_size=(32.0, 32.0),
        pixels=64,
    )
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    blue, red = frame[48, 16], frame[16, 48]  # y points up on the map, down in the image
    assert blue[2] == 255 and blue[0] < 40 and red[0] == 255 and red[2] > 40
    assert (frame[32, 32] == frame[0, 0]).all()  # the dead unit is not drawn


def test_a_greedy_battle_is_recorded_as_a_gif(env, tmp_path):
    model = EMIX("MlpPolicy", env, seed=0, **SMALL)
    (recording,) = record(model, env, tmp_path / "battle")
    assert recording.paths[0].exists() and recording.n_frames >= 2


def test_the_cli_trains_evaluates_and_records_smax_with_win_rates_and_overlapped_learning(tmp_path, capfd):
    pytest.importorskip("jaxmarl")
    from sb3_emix.zoo.cli import main
    from sb3_emix.zoo.presets import get_preset, save_preset_file

    run = tmp_path / "run"
    # smax-3m's settings but a gradient step after every 4 episodes, so that 600 steps take some
    # (the preset's first waits for 64); a preset file's train_freq list is SB3's tuple.
    preset = {**get_preset("smax-3m"), "env_kwargs": {"map_name": "3m", "n_envs": 2}}
    preset["model_kwargs"] = {**preset["model_kwargs"], "train_freq": (4, "episode"), "gradient_steps": 2}
    save_preset_file(preset, tmp_path / "smax-3m-small.json")
    env_args = ["--preset-file", str(tmp_path / "smax-3m-small.json")]
    small = ["--learning-starts", "2", "--batch-size", "2", "--eval-episodes", "4", "--overlap-learning"]
    assert main(["train", *env_args, "--timesteps", "600", *small, "--output", str(run)]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["n_updates"] > 0 and summary["overlap_learning"] and summary["settings"]["n_envs"] == 2
    assert 0 <= summary["trained_win_rate"] <= 1 and 0 <= summary["untrained_win_rate"] <= 1
    assert "successes" in np.load(run / "evaluations.npz")
    assert summary["gif"] and (run / summary["gif"]).stat().st_size > 0
    assert re.search(r"trained return .* win rate \d+\.\d%", capfd.readouterr().out)
    assert main(["evaluate", str(run / "model.zip"), *env_args, "--episodes", "4"]) == 0
    assert re.search(r"win rate \d+\.\d% \(4 episodes\)$", capfd.readouterr().out.strip())
    assert main(["record", str(run / "model.zip"), *env_args, "--output", str(tmp_path / "videos")]) == 0
    assert list((tmp_path / "videos").glob("run_episode0_return*.gif"))


def test_evaluate_team_counts_the_wins_of_the_episodes_it_evaluates(env):
    from sb3_emix.evaluation import evaluate_team

    model = EMIX("MlpPolicy", env, seed=0, **SMALL)
    result = evaluate_team(model, env, 6, seed=0)
    assert result.n_episodes == 6 and result.win_rate is not None and 0 <= result.win_rate <= 1
    assert evaluate_team(model, env, 6, seed=0) == result  # the same episodes again


def test_the_smax_presets_feed_the_learner_at_least_the_anchors_transitions_per_env_step():
    pytest.importorskip("jaxmarl")
    from sb3_emix.zoo.presets import SMAX_REPLAY_RATIO, build_team_env, get_preset

    preset = get_preset("smax-3m")
    small = {"policy_kwargs": SMALL["policy_kwargs"], "device": "cpu"}
    model = EMIX("MlpPolicy", build_team_env("smax-3m"), seed=0, **preset["model_kwargs"], **small)
    model.learn(3_000)  # past learning_starts and a few rounds
    before, steps = model._n_sampled_transitions, model.num_timesteps
    model.learn(6_000, reset_num_timesteps=False)
    ratio = (model._n_sampled_transitions - before) / (model.num_timesteps - steps)
    assert ratio >= SMAX_REPLAY_RATIO and model.replay_ratio > 0


@pytest.mark.slow
def test_qmix_learns_the_smallest_smacv2_style_scenario_within_a_short_budget():
    # smax-smacv2_5_units draws unit types and start positions anew every episode. 50k steps of the
    # preset took QMIX's greedy return (64 battles) from 0.04 to 7.50 (seed 0) and from 1.38 to 9.43
    # (seed 1), winning 12.5% and 20.3%: 4-5 min on one contended core.
    pytest.importorskip("jaxmarl")
    from sb3_emix.evaluation import evaluate_team
    from sb3_emix.zoo.presets import METHODS, build_team_env, get_preset

    name = "smax-smacv2_5_units"
    env, eval_env = build_team_env(name), build_team_env(name, n_envs=8)
    model = EMIX("MlpPolicy", env, seed=0, device="cpu", **get_preset(name)["model_kwargs"], **METHODS["QMIX"])
    untrained = evaluate_team(model, eval_env, 32, seed=1000)
    model.learn(50_000, log_interval=None)
    trained = evaluate_team(model, eval_env, 32, seed=1000)
    assert trained.return_mean > untrained.return_mean + 3.0, (untrained, trained)
