"""EMIX's own checks of its numeric arguments: a bad value is named, with its allowed range.

Without them a negative learning rate, say, surfaces as torch's "Invalid learning rate: -1.0"
from inside RMSprop, and an epsilon above 1 never surfaces at all.
"""

from __future__ import annotations

import math
import numbers
from typing import Any


def _check(name: str, value: Any, ok: bool, allowed: str, meaning: str) -> None:
    if not ok:
        raise ValueError(f"{name} must be {allowed} ({meaning}), got {value!r}")


def _number(value: Any) -> bool:
    # numbers.Real takes numpy's scalars too (a tuned or YAML value may be one); a bool is no setting here.
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def check_arguments(
    learning_rate: Any,
    buffer_size: int,
    learning_starts: int,
    batch_size: int,
    gamma: float,
    beta: float,
    target_update_interval: int,
    exploration_initial_eps: float,
    exploration_final_eps: float,
    exploration_steps: int,
    gradient_steps: int,
    max_grad_norm: float,
) -> None:
    """
    Refuse values of :class:`~sb3_emix.EMIX`'s numeric arguments that cannot train.

    :param learning_rate: a positive number, or a schedule (a callable of the remaining progress)
    :param buffer_size: replay buffer capacity in episodes, at least 1
    :param learning_starts: episodes before the first gradient step, at least 0
    :param batch_size: episodes per gradient step, 1 to ``buffer_size``
    :param gamma: discount factor in [0, 1]
    :param beta: weight of the surprise term, at least 0
    :param target_update_interval: collected episodes between target updates, at least 1
    :param exploration_initial_eps: initial epsilon in [0, 1]
    :param exploration_final_eps: final epsilon in [0, 1]
    :param exploration_steps: joint steps of the epsilon schedule, at least 0
    :param gradient_steps: gradient steps per ``train_freq``, at least 0
    :param max_grad_norm: gradient-norm clip, above 0
    """
    if not callable(learning_rate):
        lr_ok = _number(learning_rate) and learning_rate > 0
        _check("learning_rate", learning_rate, lr_ok, "> 0", "a constant, or a schedule of the remaining progress")
    _check("buffer_size", buffer_size, buffer_size >= 1, ">= 1", "replay buffer capacity in episodes")
    _check("batch_size", batch_size, batch_size >= 1, ">= 1", "episodes per gradient step")
    if batch_size > buffer_size:
        raise ValueError(
            f"batch_size={batch_size} episodes is more than the replay buffer holds (buffer_size={buffer_size} "
            "episodes), so no gradient step could ever be taken: lower batch_size or raise buffer_size."
        )
    _check("learning_starts", learning_starts, learning_starts >= 0, ">= 0", "episodes before the first update")
    _check("gamma", gamma, _number(gamma) and 0 <= gamma <= 1, "in [0, 1]", "the discount factor")
    _check("beta", beta, _number(beta) and beta >= 0, ">= 0", "weight of the surprise term; 0 disables it")
    _check(
        "target_update_interval",
        target_update_interval,
        target_update_interval >= 1,
        ">= 1",
        "collected episodes between target updates",
    )
    for name, eps in (
        ("exploration_initial_eps", exploration_initial_eps),
        ("exploration_final_eps", exploration_final_eps),
    ):
        _check(name, eps, _number(eps) and 0 <= eps <= 1, "in [0, 1]", "a probability of acting at random")
    _check(
        "exploration_steps", exploration_steps, exploration_steps >= 0, ">= 0", "joint steps of the epsilon schedule"
    )
    if gradient_steps < 0:
        raise ValueError(
            f"gradient_steps must be >= 0 (gradient steps per train_freq), got {gradient_steps}; "
            "EMIX trains on whole episodes, so SB3's -1 ('one per collected step') has no meaning here."
        )
    _check("max_grad_norm", max_grad_norm, _number(max_grad_norm) and max_grad_norm > 0, "> 0", "the gradient clip")
