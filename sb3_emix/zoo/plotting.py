"""The learning curve of a run folder: training episodes, greedy evaluations and win rates."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from sb3_emix.evaluation import TeamEvaluation


def read_progress(path: Path, x_key: str, y_key: str) -> tuple[np.ndarray, np.ndarray]:
    """
    Rows of SB3's progress.csv where both columns are set (other rows log other keys).

    :param path: the CSV (missing: no rows)
    :param x_key: the x column
    :param y_key: the y column
    :return: the two columns' values
    """
    xs, ys = [], []
    if path.exists():
        with path.open(newline="") as file:
            for row in csv.DictReader(file):
                if row.get(x_key) and row.get(y_key):
                    xs.append(float(row[x_key]))
                    ys.append(float(row[y_key]))
    return np.array(xs), np.array(ys)


def _mark_final(ax: Any, step: int, value: float, text: str, n_episodes: int) -> None:
    """The final greedy evaluation on ``ax``: a star of its own colour, its value beside it."""
    label = f"final greedy evaluation ({n_episodes} episodes): {text}"
    ax.plot([step], [value], marker="*", markersize=14, color="tab:red", linestyle="none", label=label)
    ax.annotate(text, (step, value), xytext=(-8, 8), textcoords="offset points", ha="right", color="tab:red")


def plot_learning_curve(
    out_dir: Path,
    untrained_mean: float | None = None,
    title: str = "EMIX",
    untrained_win_rate: float | None = None,
    final: TeamEvaluation | None = None,
    final_step: int | None = None,
) -> Path:
    """
    Plot ``rollout/ep_rew_mean`` (epsilon-greedy training episodes) from ``progress.csv`` and the
    greedy evaluations of ``evaluations.npz`` against joint env steps; where the env reports wins
    (SMAX), the greedy win rate in a second panel. The final greedy evaluation (the number
    ``sb3-emix train`` prints and ``summary.json`` keeps) is a marker of its own, with its value:
    it plays other episodes than ``EvalCallback``'s last evaluation, after the last gradient steps.

    :param out_dir: the run folder holding ``progress.csv`` and ``evaluations.npz``
    :param untrained_mean: greedy return before training, drawn at step 0
    :param title: plot title
    :param untrained_win_rate: greedy win rate before training, drawn at step 0
    :param final: the greedy evaluation after training (``None``: not drawn)
    :param final_step: the joint env steps it was taken at (default: the last evaluation's)
    :return: path of the written ``learning_curve.png``
    """
    import matplotlib

    matplotlib.use("Agg")  # no display on servers and CI
    import matplotlib.pyplot as plt

    eval_path = out_dir / "evaluations.npz"
    data = dict(np.load(eval_path)) if eval_path.exists() else {}
    wins = data.get("successes")
    has_wins = wins is not None and wins.size > 0
    fig, axes = plt.subplots(2 if has_wins else 1, 1, figsize=(7, 7 if has_wins else 4.5), sharex=True, squeeze=False)
    ax = axes[0, 0]
    steps, returns = read_progress(out_dir / "progress.csv", "time/total_timesteps", "rollout/ep_rew_mean")
    if len(steps):
        ax.plot(steps, returns, label="training episodes (epsilon-greedy, rollout/ep_rew_mean)")
    eval_steps = data.get("timesteps", np.zeros(0))
    eval_mean = data["results"].mean(1) if "results" in data else np.zeros(0)
    eval_std = data["results"].std(1) if "results" in data else np.zeros(0)
    if untrained_mean is not None:
        eval_steps = np.concatenate([[0], eval_steps])
        eval_mean = np.concatenate([[untrained_mean], eval_mean])
        eval_std = np.concatenate([[0.0], eval_std])
    if len(eval_steps):
        n_eval = data["results"].shape[1] if "results" in data else 0
        label = f"greedy evaluations during training (EvalCallback, mean, std of {n_eval} episodes)"
        ax.errorbar(eval_steps, eval_mean, yerr=eval_std, marker="o", capsize=3, label=label)
    if final_step is None and len(eval_steps):
        final_step = int(eval_steps[-1])
    if final is not None and final_step is not None:
        _mark_final(ax, final_step, final.return_mean, f"{final.return_mean:.4g}", final.n_episodes)
    ax.set_ylabel("team episode return")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    if has_wins:
        rates, win_steps = 100 * wins.mean(1), data["timesteps"]
        if untrained_win_rate is not None:
            rates, win_steps = np.concatenate([[100 * untrained_win_rate], rates]), np.concatenate([[0], win_steps])
        axes[1, 0].plot(win_steps, rates, marker="o", color="tab:green", label="greedy win rate during training")
        if final is not None and final.win_rate is not None and final_step is not None:
            rate = 100 * final.win_rate
            _mark_final(axes[1, 0], final_step, rate, f"{rate:.1f}%", final.n_episodes)
        axes[1, 0].set_ylabel("win rate (%)")
        axes[1, 0].set_ylim(-2, 102)
        axes[1, 0].legend(loc="best", fontsize=8)
    for panel in axes[:, 0]:
        panel.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("joint env steps (time/total_timesteps)")
    fig.tight_layout()
    path = out_dir / "learning_curve.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
