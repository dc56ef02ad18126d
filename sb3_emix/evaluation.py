"""Greedy evaluation of a team policy: the return, and the win rate where the env reports wins."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv


@dataclass(frozen=True)
class TeamEvaluation:
    """
    What :func:`evaluate_team` measured.

    :param return_mean: mean team return over the episodes
    :param return_std: its standard deviation
    :param win_rate: fraction of episodes won (SB3's ``info["is_success"]`` at an episode's end,
        which SMAX sets), ``None`` where the env reports none
    :param n_episodes: episodes evaluated
    """

    return_mean: float
    return_std: float
    win_rate: float | None
    n_episodes: int

    def describe(self) -> str:
        """
        One line for people: ``"return 12.3 +/- 4.5, win rate 81.2% (128 episodes)"``.

        :return: the line
        """
        text = f"return {self.return_mean:.3f} +/- {self.return_std:.3f}"
        if self.win_rate is not None:
            text += f", win rate {100 * self.win_rate:.1f}%"
        return f"{text} ({self.n_episodes} episodes)"


def evaluate_team(model: Any, env: VecEnv, n_episodes: int, seed: int | None = None) -> TeamEvaluation:
    """
    Greedy (``deterministic=True``) team return and win rate over ``n_episodes`` episodes, with
    SB3's ``evaluate_policy``; a win is an episode whose last info has ``is_success`` true.

    :param model: the model (anything ``evaluate_policy`` takes)
    :param env: a team VecEnv in ``VecMonitor``
    :param n_episodes: episodes to evaluate
    :param seed: seed of the env's resets first (``None``: leave them), so that two models are
        evaluated on the same episodes
    :return: the evaluation
    """
    if seed is not None:
        env.seed(seed)
    wins: list[bool] = []

    def record_win(local_vars: dict[str, Any], _globals: dict[str, Any]) -> None:
        # evaluate_policy calls this for the copies whose episodes still count, before counting.
        info = local_vars["info"]
        if local_vars["done"] and "episode" in info and "is_success" in info:
            wins.append(bool(info["is_success"]))

    returns, _ = evaluate_policy(
        model, env, n_eval_episodes=n_episodes, deterministic=True, return_episode_rewards=True, callback=record_win
    )
    returns = np.asarray(returns, dtype=np.float64)
    win_rate = float(np.mean(wins)) if wins and len(wins) == len(returns) else None
    return TeamEvaluation(float(returns.mean()), float(returns.std()), win_rate, len(returns))
