import itertools
import re
import sys
from pathlib import Path

import cloudpickle
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from sb3_emix.envs import (
    LBFParallelEnv,
    MatrixGameEnv,
    RwareParallelEnv,
    climbing_game,
    penalty_game,
    simple_speaker_listener,
)


def _lbf(**kwargs):
    pytest.importorskip("lbforaging")
    return LBFParallelEnv(**kwargs)


def _rware(**kwargs):
    pytest.importorskip("rware")
    return RwareParallelEnv(**kwargs)


ENV_FACTORIES = {
    "climbing": climbing_game,
    "penalty_3_steps": lambda: penalty_game(n_steps=3),
    "lbf": lambda: _lbf(max_episode_steps=20),
    "lbf_partial_obs": lambda: _lbf(env_id="Foraging-2s-8x8-3p-2f-v3", max_episode_steps=20),
    "rware": lambda: _rware(max_steps=20),
    "speaker_listener": lambda: simple_speaker_listener(max_cycles=25, continuous_actions=False),
}


def _run(env, n_steps, seed=0):
    """Step an env with seeded random actions and return the last step's results."""
    rng = np.random.default_rng(seed)
    for _ in range(n_steps):
        result = env.step({a: int(rng.integers(env.action_space(a).n)) for a in env.agents})
    return result


def _check_obs_and_state(env, obs):
    for agent, o in obs.items():
        space = env.observation_space(agent)
        assert space.dtype == np.float32 and len(space.shape) == 1
        assert o.dtype == np.float32 and space.contains(o)
    state = env.state()
    assert state.dtype == np.float32 and state.shape == env.state_space.shape
    assert env.state_space.contains(state)


@pytest.mark.parametrize("name", ENV_FACTORIES)
def test_parallel_api_and_spaces(name):
    env = ENV_FACTORIES[name]()
    parallel_api_test(env, num_cycles=50)
    obs, _ = env.reset(seed=0)
    _check_obs_and_state(env, obs)
    _check_obs_and_state(env, _run(env, 1)[0])


# mpe2 pickles an env as its constructor arguments (EzPickle), so a pickled env starts unreset:
# only the adapters of this package are checked mid-episode.
@pytest.mark.parametrize("name", [name for name in ENV_FACTORIES if name != "speaker_listener"])
def test_cloudpickle_round_trip(name):
    env = cloudpickle.loads(cloudpickle.dumps(ENV_FACTORIES[name]()))
    env.reset(seed=3)
    clone = cloudpickle.loads(cloudpickle.dumps(env))
    for a, b in zip(_run(env, 1, seed=1), _run(clone, 1, seed=1)):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_equal(a[k], b[k])
    np.testing.assert_equal(env.state(), clone.state())


def test_matrix_game_rewards_are_payoff_entries():
    for env, payoff in [
        (climbing_game(), [[11, -30, 0], [-30, 7, 6], [0, 0, 5]]),
        (penalty_game(k=-7.0), [[-7, 0, 10], [0, 2, 0], [10, 0, -7]]),
    ]:
        for a0, a1 in itertools.product(range(3), range(3)):
            obs, _ = env.reset()
            np.testing.assert_array_equal(obs["agent_0"], [1.0])
            _, rewards, terms, truncs, _ = env.step({"agent_0": a0, "agent_1": a1})
            assert rewards == {"agent_0": payoff[a0][a1], "agent_1": payoff[a0][a1]}
            assert all(terms.values()) and not any(truncs.values())
            assert env.agents == []


def test_matrix_game_terminates_after_n_steps():
    env = MatrixGameEnv(np.arange(4.0).reshape(2, 2), name="test", n_steps=3)
    obs, _ = env.reset()
    for t in range(3):
        np.testing.assert_array_equal(obs["agent_1"], np.eye(3)[t])
        obs, rewards, terms, truncs, _ = env.step({"agent_0": 1, "agent_1": 0})
        assert rewards["agent_0"] == 2.0
        assert terms["agent_0"] == (t == 2) and not truncs["agent_0"]
    np.testing.assert_array_equal(env.state(), np.zeros(3))


def test_lbf_time_limit_is_truncation():
    env = _lbf(max_episode_steps=3)
    env.reset(seed=0)
    for t in range(3):
        # NONE never collects food, so only the time limit can end the episode.
        _, _, terms, truncs, _ = env.step({a: 0 for a in env.agents})
        assert not any(terms.values())
        assert all(truncs.values()) == (t == 2)
    assert env.agents == []


def test_lbf_all_food_collected_is_termination():
    env = _lbf(env_id="Foraging-5x5-2p-1f-coop-v3", max_episode_steps=500)
    _, infos = env.reset(seed=0)
    rng = np.random.default_rng(0)
    total = 0.0
    for _ in range(500):
        # Load whenever possible, otherwise move randomly: coop food needs both agents loading.
        actions = {}
        for agent in env.agents:
            mask = infos[agent]["action_mask"]
            actions[agent] = 5 if mask[5] else int(rng.choice(np.flatnonzero(mask)))
        _, rewards, terms, truncs, infos = env.step(actions)
        total += sum(rewards.values())
        if any(terms.values()) or any(truncs.values()):
            break
    assert all(terms.values()) and not any(truncs.values())
    assert env._env.unwrapped.field.sum() == 0
    assert total == pytest.approx(1.0)


def test_lbf_action_masks_match_valid_actions():
    env = _lbf(max_episode_steps=50)
    _, infos = env.reset(seed=0)
    lbf = env._env.unwrapped
    rng = np.random.default_rng(0)
    for _ in range(30):
        masks = [infos[a]["action_mask"] for a in env.possible_agents]
        assert all(m.dtype == np.int8 and m.shape == (6,) for m in masks)
        joint_from_masks = set(itertools.product(*[np.flatnonzero(m).tolist() for m in masks]))
        assert joint_from_masks == {tuple(a.value for a in joint) for joint in lbf.get_valid_actions()}
        actions = {a: int(rng.choice(np.flatnonzero(infos[a]["action_mask"]))) for a in env.agents}
        _, _, terms, truncs, infos = env.step(actions)
        if any(terms.values()) or any(truncs.values()):
            _, infos = env.reset()


def test_lbf_state_is_full_state():
    env = _lbf(env_id="Foraging-2s-8x8-3p-2f-v3")
    env.reset(seed=0)
    lbf = env._env.unwrapped
    state = env.state().reshape(-1, 3)
    players = state[lbf.max_num_food :]
    np.testing.assert_array_equal(players, [[*p.position, p.level] for p in lbf.players])
    food = state[: lbf.max_num_food]
    np.testing.assert_array_equal(food[:, 2].sum(), lbf.field.sum())
    for row, col, level in food[food[:, 2] > 0].astype(int):
        assert lbf.field[row, col] == level


def test_rware_time_limit_is_truncation():
    env = _rware(max_steps=5)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(env.state(), np.concatenate([obs[a] for a in env.possible_agents]))
    for t in range(5):
        _, _, terms, truncs, infos = env.step({a: 0 for a in env.agents})
        assert not any(terms.values())
        assert all(truncs.values()) == (t == 4)
        assert "action_mask" not in infos["agent_0"]
    assert env.agents == []


def test_missing_env_package_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "lbforaging", None)
    # sb3-emix is not on a package registry yet: the extras install from a clone.
    with pytest.raises(ImportError, match=r'clone.*pip install -e "\.\[envs\]".*pip install lbforaging'):
        LBFParallelEnv()


def test_docs_install_the_extras_from_the_repository():
    repo = Path(__file__).resolve().parents[1]
    for path in [repo / "README.md", *sorted((repo / "docs").glob("*.md")), *sorted((repo / "sb3_emix").rglob("*.py"))]:
        # No registry has sb3-emix yet, so 'pip install "sb3-emix[envs]"' fails for every reader.
        assert not re.search(r"pip install [\"']?sb3[-_]emix", path.read_text()), path


@pytest.mark.parametrize("task", ["simple_spread", "simple_tag", "simple_formation", "simple_line"])
def test_mpe2_tasks_renamed_in_mpe2_1_2_resolve_to_the_installed_version(task):
    from pettingzoo.utils.env import ParallelEnv

    from sb3_emix.envs import mpe2_env, mpe2_module_name

    assert re.fullmatch(rf"mpe2\.{task}_v[0-9]+", mpe2_module_name(task))
    env = mpe2_env(task, continuous_actions=False)
    assert isinstance(env, ParallelEnv)
    env.close()


def test_mpe2_name_lookup_takes_the_newest_version_present(tmp_path, monkeypatch):
    import mpe2

    from sb3_emix.envs import mpe2_module_name

    # A stand-in for mpe2 1.1's layout, with an older version beside it.
    for name in ("simple_spread_v2.py", "simple_spread_v3.py", "simple_tag_v3.py"):
        (tmp_path / name).write_text("")
    monkeypatch.setattr(mpe2, "__path__", [str(tmp_path)])
    assert mpe2_module_name("simple_spread") == "mpe2.simple_spread_v3"
    with pytest.raises(ValueError, match="no task 'simple_sprea'.*simple_spread, simple_tag"):
        mpe2_module_name("simple_sprea")


def test_speaker_listener_pads_the_speaker_and_masks_its_padded_actions():
    env = simple_speaker_listener(max_cycles=25, continuous_actions=False)
    obs, infos = env.reset(seed=0)
    assert {a: o.shape for a, o in obs.items()} == {"speaker_0": (11,), "listener_0": (11,)}
    assert not obs["speaker_0"][3:].any()  # the speaker's 3 observations, then zeros
    for info in [infos, _run(env, 3)[4]]:
        assert info["speaker_0"]["action_mask"].tolist() == [1, 1, 1, 0, 0]
        assert info["listener_0"]["action_mask"].all()


def test_emix_never_takes_the_speakers_padded_actions():
    from sb3_emix import EMIX, make_team_vec_env

    env = make_team_vec_env(lambda: simple_speaker_listener(max_cycles=25, continuous_actions=False), n_envs=2)
    model = EMIX("MlpPolicy", env, seed=0, device="cpu", learning_starts=10_000)
    obs = env.reset()
    for _ in range(100):  # epsilon is 1 before learning_starts: the actions are random
        actions, _ = model.predict(obs, deterministic=False)
        assert (actions[:, 0] < 3).all()
        obs, *_ = env.step(actions)
