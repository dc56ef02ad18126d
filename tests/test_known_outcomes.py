"""Learning outcomes the literature predicts, on the matrix games and on simple_spread.

The matrix games (Claus & Boutilier, 1998) are one-step cooperative games with both agents
paid ``payoff[a0, a1]``:

    climbing            penalty (k = -100)
      11 -30   0          k   0  10
     -30   7   6          0   2   0
       0   0   5         10   0   k

Their optima sit next to heavy miscoordination penalties. Under exploration every agent
judges an action by its payoff averaged over the partner's exploratory actions (relative
overgeneralisation): in the climbing game action 0 averages (11 - 30 + 0) / 3 < 0, the worst of
the three, and in the penalty game the optimal actions 0 and 2 average (k + 0 + 10) / 3 = -30
against 2/3 for the safe action 1. Independent learners therefore settle on (2, 2) = 5 or
(1, 1) = 7 in the climbing game and on the safe (1, 1) = 2 in the penalty game with large |k|
(Claus & Boutilier, 1998). A monotonic factorisation cannot represent these payoffs either:
QTRAN (Son et al., 2019, https://arxiv.org/abs/1905.05408) and Weighted QMIX (Rashid et al.,
2020, https://arxiv.org/abs/2006.10800) report VDN and QMIX missing the optimum of
non-monotonic one-step matrix games. EMIX and TwinQMIX keep QMIX's monotonic mixer (the
energy term and the Maxmin target change the TD target, not what the mixer can represent), so
the same failure is expected of them.

What we measured (presets ``climbing`` and ``penalty``, seeds 0-3, 5000 steps, greedy joint
action every 500 steps; epsilon reaches 0.01 at 2000 steps):

- climbing: VDN (2, 2) = 5 on every seed and checkpoint; TwinQMIX (2, 2) on all; QMIX (2, 2) on
  seeds 0 and 2 and (1, 2) = 6 on seeds 1 and 3 (seed 2 is miscoordinated, (0, 2) = 0, at 500
  and 1000 steps, then (2, 2) from 1500 on); EMIX (2, 2) on seeds 0, 2, 3 and on seed 1 until
  2500 steps, then (1, 2) = 6. No run ever chose the optimum (0, 0).
- penalty: the safe (1, 1) = 2 for all four methods, every seed, every checkpoint.

The tests train each method on seed 0 with the presets' settings and assert the sets above: on
the climbing game, after the presets' 2000 exploration steps, the climbing path {(2, 2), (1, 2),
(1, 1)} (payoffs 5, 6, 7: neither the optimum nor any of the five cells worth <= 0); on the
penalty game, after 1000 steps (epsilon 0.5; every run above had settled by 500), a coordinated
action (2 or 10, none of the six cells worth <= 0), for VDN exactly the safe (1, 1).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecMonitor

from sb3_emix import EMIX, make_team_vec_env
from sb3_emix.evaluation import evaluate_team
from sb3_emix.zoo.presets import METHODS, build_team_env, get_preset, make_env

# The presets anneal epsilon over 2000 steps. The climbing game is read when epsilon reaches
# 0.01 (QMIX can still be miscoordinated at 1000 steps, see above); the penalty game, where every
# measured run had settled by 500 steps, at 1000, to keep this file near three minutes.
MATRIX_STEPS = {"climbing": 2000, "penalty": 1000}
MATRIX_SEED = 0
# EMIX's update costs about three times QMIX's on the matrix games (its surprise mixer): the
# EMIX runs are the slow ones.
MATRIX_CASES = [pytest.param(m, marks=pytest.mark.slow) if m == "EMIX" else m for m in METHODS]


@functools.cache
def greedy_joint_action(game: str, method: str, seed: int = MATRIX_SEED) -> tuple[int, int]:
    """Train ``method`` on the preset ``game`` and return its greedy joint action (cached per module)."""
    preset = get_preset(game)
    env = make_team_vec_env(make_env(game), **preset["team_kwargs"])
    model = EMIX("MlpPolicy", env, seed=seed, device="cpu", **preset["model_kwargs"], **METHODS[method])
    model.learn(MATRIX_STEPS[game])
    obs = model.get_env().reset()
    actions, _ = model.predict(obs, deterministic=True)
    return int(actions[0, 0]), int(actions[0, 1])


@pytest.mark.parametrize("method", MATRIX_CASES)
def test_climbing_game_settles_on_the_climbing_path_not_the_optimum(method):
    """
    Relative overgeneralisation: no method finds the optimum (0, 0) = 11; each lands on a joint
    action of the lower-right block that independent learners climb through, (2, 2) = 5,
    (1, 2) = 6 or (1, 1) = 7, never on a miscoordinated cell (payoff <= 0).

    Measured (seeds 0-3): VDN and TwinQMIX (2, 2) on every seed; QMIX (2, 2) or (1, 2); EMIX
    (2, 2), and (1, 2) on seed 1 after 2500 steps. Seed 0 at 2000 steps: (2, 2) for all four.
    """
    payoff = make_env("climbing").payoff
    joint = greedy_joint_action("climbing", method)
    assert joint in {(2, 2), (1, 2), (1, 1)}, f"{method}: greedy {joint}, payoff {payoff[joint]:.0f}"


@pytest.mark.parametrize("method", MATRIX_CASES)
def test_penalty_game_never_miscoordinates(method):
    """
    With k = -100 the methods coordinate: a joint action worth 10 (an optimum) or 2 (the safe
    one), never one of the six cells worth 0 or k.

    Measured (seeds 0-3, all four methods): the safe (1, 1) = 2 at every checkpoint from 500 to
    5000 steps, as the literature predicts for large |k|.
    """
    payoff = make_env("penalty").payoff
    joint = greedy_joint_action("penalty", method)
    assert payoff[joint] in (2.0, 10.0), f"{method}: greedy {joint}, payoff {payoff[joint]:.0f}"


def test_vdn_takes_the_safe_action_of_the_penalty_game():
    """
    VDN fits Q_tot as Q_0(a0) + Q_1(a1). Fitted to near-uniform exploration, each Q_n(a) is the
    action's payoff averaged over the partner: -30 for actions 0 and 2, 2/3 for action 1. So VDN
    starts on (1, 1), and nothing it sees from there (its neighbours pay 0) moves it.
    Measured: (1, 1) on seeds 0-3 at every checkpoint.
    """
    assert greedy_joint_action("penalty", "VDN") == (1, 1)


# simple_spread, N = 3, local_ratio 0 (the preset), EMIX with the paper's defaults.
SPREAD_STEPS = 20_000
SPREAD_EVAL_SEED = 123
SPREAD_EVAL_EPISODES = 10


def _spread_return(policy, env) -> float:
    """Greedy team return of ``policy`` (a model, or a function of the observation) on fixed episodes."""
    env.seed(SPREAD_EVAL_SEED)
    if isinstance(policy, EMIX):
        return float(evaluate_policy(policy, env, n_eval_episodes=SPREAD_EVAL_EPISODES, deterministic=True)[0])
    returns, total = [], 0.0
    obs = env.reset()
    while len(returns) < SPREAD_EVAL_EPISODES:
        obs, rewards, dones, _ = env.step(policy(obs))
        total += float(rewards[0])
        if dones[0]:
            returns.append(total)
            total = 0.0
    return float(np.mean(returns))


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_emix_learns_simple_spread_in_20k_steps(seed):
    """
    20k steps (800 episodes, epsilon still 0.6) take EMIX well past its untrained policy, and
    past standing still, on the same 10 evaluation episodes.

    Measured, greedy team return over the 10 episodes (seeds 0 / 1 / 2 / 3), evaluated during
    training (just before the gradient step of the episode ending there): untrained -243 / -158
    / -331 / -201; at 15k steps -112 / -178 / -137 / -166; at 17.5k -108 / -115 / -111 / -119; at
    20k -105 / -109 / -110 / -112. This test, after 20k steps and that last gradient step: -107.7
    (seed 0) and -115.8 (seed 1), i.e. 135 and 42 above the untrained policy. Standing still
    (action 0) scores -130.7 and uniformly random actions -147 on these episodes. At 15k, seed 1
    is worse than both: the budget is the smallest round one that is safe.
    """
    model = EMIX("MlpPolicy", make_env("simple_spread"), seed=seed, device="cpu")
    env = make_team_vec_env(make_env("simple_spread"))
    untrained = _spread_return(model, env)
    standing_still = _spread_return(lambda obs: np.zeros((1, 3), dtype=np.int64), env)
    model.learn(SPREAD_STEPS)
    trained = _spread_return(model, env)
    print(f"seed {seed}: untrained {untrained:.1f}, standing still {standing_still:.1f}, trained {trained:.1f}")
    assert trained > untrained + 30.0, (untrained, trained)
    assert trained > standing_still, (standing_still, trained)


# mpe2's other cooperative presets, EMIX's defaults: (budget, the least gain in greedy team return
# over the untrained policy on 20 fixed episodes). Measured in the docstring below.
MPE2_PRESET_CHECKS = {
    "simple_reference": (25_000, 4.0),
    "simple_speaker_listener": (15_000, 20.0),
    "simple_formation": (30_000, 5.0),
    "simple_line": (30_000, 5.0),
}


def _preset_returns(name: str, budget: int, seed: int) -> tuple[float, float]:
    """Greedy team return of the preset's model untrained and after ``budget`` steps."""
    preset = get_preset(name)
    model = EMIX("MlpPolicy", build_team_env(name), seed=seed, device="cpu", **preset["model_kwargs"])
    env = VecMonitor(build_team_env(name))
    untrained = evaluate_team(model, env, 20, seed=SPREAD_EVAL_SEED).return_mean
    model.learn(budget)
    return untrained, evaluate_team(model, env, 20, seed=SPREAD_EVAL_SEED).return_mean


@pytest.mark.slow
@pytest.mark.parametrize("name", MPE2_PRESET_CHECKS)
def test_mpe2_cooperative_presets_learn_within_a_short_budget(name):
    """
    Each preset, trained for its budget on seed 0, beats its untrained policy by the margin.

    Measured (greedy team return on these 20 episodes, untrained -> trained, seed 0 / seed 1):
    simple_reference at 25k -31.6 -> -21.3 / -27.5 -> -20.3; simple_speaker_listener at 15k
    -87.1 -> -25.2 / -36.8 -> -29.6 (seed 1's untrained speaker happens to be good);
    simple_formation at 30k -35.0 -> -18.4 / -18.3 -> -13.1; simple_line at 30k -33.7 -> -17.9 /
    -30.4 -> -18.7. simple_formation and simple_line barely move before 20k steps.
    """
    budget, margin = MPE2_PRESET_CHECKS[name]
    untrained, trained = _preset_returns(name, budget, seed=0)
    print(f"{name}: untrained {untrained:.2f}, trained {trained:.2f}")
    assert trained > untrained + margin, (untrained, trained)
