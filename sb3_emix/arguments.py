"""EMIX's own checks of its arguments: a bad value is named, with its allowed range.

Without them a negative learning rate, say, surfaces as torch's "Invalid learning rate: -1.0"
from inside RMSprop, and an epsilon above 1 never surfaces at all. ``learning_starts`` and
``batch_size`` count episodes, unlike DQN's steps, so ``learn`` also warns (once) when it cannot
reach the first gradient step.
"""

from __future__ import annotations

import math
import numbers
import warnings
from typing import Any

from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_emix.mixers import MIXERS, Mixer, VDNMixer
from sb3_emix.surprise import SURPRISE_UPDATES


def _check(name: str, value: Any, ok: bool, allowed: str, meaning: str) -> None:
    if not ok:
        raise ValueError(f"{name} must be {allowed} ({meaning}), got {value!r}")


def _number(value: Any) -> bool:
    # numbers.Real takes numpy's scalars too (a tuned or YAML value may be one); a bool is no setting here.
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def policy_class(policy: str | type, aliases: dict[str, type]) -> type:
    """
    The policy class of a policy argument; SB3 refuses the ``"MlpPolicy"`` string with Dict
    observations but accepts the class.

    :param policy: a policy class or one of ``aliases``
    :param aliases: the algorithm's ``policy_aliases``
    :return: the class
    """
    if not isinstance(policy, str):
        return policy
    if policy not in aliases:
        raise ValueError(f"Unknown policy {policy!r}; EMIX has {list(aliases)}")
    return aliases[policy]


def check_surprise_update(surprise_update: Any) -> None:
    """
    Refuse a reading of the surprise term that EMIX does not have.

    :param surprise_update: one of :data:`~sb3_emix.surprise.SURPRISE_UPDATES`
    """
    if surprise_update not in SURPRISE_UPDATES:
        raise ValueError(f"surprise_update must be one of {SURPRISE_UPDATES}, got {surprise_update!r}")


def check_structure_arguments(
    mixer: str, mixer_class: type[Mixer] | None, surprise_update: str, n_target_mixers: int
) -> type[Mixer]:
    """
    Refuse network settings that cannot be built, and name the mixer's class.

    :param mixer: name of a mixer in :data:`~sb3_emix.mixers.MIXERS`
    :param mixer_class: a :class:`~sb3_emix.mixers.Mixer` subclass to use instead (``None``: the named one)
    :param surprise_update: reading of the surprise term (:func:`check_surprise_update`)
    :param n_target_mixers: target mixers of the Maxmin, at least 1 (1 with VDN)
    :return: the mixer's class
    """
    if mixer_class is None:
        if mixer not in MIXERS:
            raise ValueError(f"mixer must be one of {list(MIXERS)} (or pass policy_kwargs mixer_class), got {mixer!r}")
        mixer_class = MIXERS[mixer]
    elif not (isinstance(mixer_class, type) and issubclass(mixer_class, Mixer)):
        raise TypeError(f"mixer_class must be a subclass of sb3_emix.mixers.Mixer, got {mixer_class!r}")
    check_surprise_update(surprise_update)
    if n_target_mixers < 1:
        raise ValueError(f"n_target_mixers must be >= 1, got {n_target_mixers}")
    if issubclass(mixer_class, VDNMixer) and n_target_mixers > 1:
        raise ValueError(
            f"n_target_mixers={n_target_mixers} with VDN: VDN's mixer has no parameters, so its target "
            "mixers would all be the same sum and the Maxmin a no-op. Use n_target_mixers=1."
        )
    return mixer_class


def check_buffer_arguments(buffer_size: int, learning_starts: int, batch_size: int) -> None:
    """
    Refuse replay settings that cannot train.

    :param buffer_size: replay buffer capacity in episodes, at least 1
    :param learning_starts: episodes before the first gradient step, at least 0
    :param batch_size: episodes per gradient step, 1 to ``buffer_size``
    """
    _check("buffer_size", buffer_size, buffer_size >= 1, ">= 1", "replay buffer capacity in episodes")
    _check("batch_size", batch_size, batch_size >= 1, ">= 1", "episodes per gradient step")
    if batch_size > buffer_size:
        raise ValueError(
            f"batch_size={batch_size} episodes is more than the replay buffer holds (buffer_size={buffer_size} "
            "episodes), so no gradient step could ever be taken: lower batch_size or raise buffer_size."
        )
    _check("learning_starts", learning_starts, learning_starts >= 0, ">= 0", "episodes before the first update")


def check_update_arguments(
    learning_rate: Any,
    gamma: float,
    beta: float,
    max_grad_norm: float,
    gradient_steps: int,
    target_update_interval: int,
) -> None:
    """
    Refuse update settings that cannot train.

    :param learning_rate: a positive number, or a schedule (a callable of the remaining progress)
    :param gamma: discount factor in [0, 1]
    :param beta: weight of the surprise term, at least 0
    :param max_grad_norm: gradient-norm clip, above 0
    :param gradient_steps: gradient steps per ``train_freq``, at least 0
    :param target_update_interval: gradient steps between target updates, at least 1
    """
    if not callable(learning_rate):
        lr_ok = _number(learning_rate) and learning_rate > 0
        _check("learning_rate", learning_rate, lr_ok, "> 0", "a constant, or a schedule of the remaining progress")
    _check("gamma", gamma, _number(gamma) and 0 <= gamma <= 1, "in [0, 1]", "the discount factor")
    _check("beta", beta, _number(beta) and beta >= 0, ">= 0", "weight of the surprise term; 0 disables it")
    _check("max_grad_norm", max_grad_norm, _number(max_grad_norm) and max_grad_norm > 0, "> 0", "the gradient clip")
    if gradient_steps < 0:
        raise ValueError(
            f"gradient_steps must be >= 0 (gradient steps per train_freq), got {gradient_steps}; "
            "EMIX trains on whole episodes, so SB3's -1 ('one per collected step') has no meaning here."
        )
    _check(
        "target_update_interval",
        target_update_interval,
        target_update_interval >= 1,
        ">= 1",
        "gradient steps between target updates",
    )


def check_exploration_arguments(
    exploration_initial_eps: float, exploration_final_eps: float, exploration_steps: int
) -> None:
    """
    Refuse an epsilon schedule that is not one.

    :param exploration_initial_eps: initial epsilon in [0, 1]
    :param exploration_final_eps: final epsilon in [0, 1]
    :param exploration_steps: joint steps of the epsilon schedule, at least 0
    """
    for name, eps in (
        ("exploration_initial_eps", exploration_initial_eps),
        ("exploration_final_eps", exploration_final_eps),
    ):
        _check(name, eps, _number(eps) and 0 <= eps <= 1, "in [0, 1]", "a probability of acting at random")
    _check(
        "exploration_steps", exploration_steps, exploration_steps >= 0, ">= 0", "joint steps of the epsilon schedule"
    )


class NoGradientStepWarning(UserWarning):
    """``learn`` takes (or took) no gradient step: the replay buffer cannot reach the first batch."""


def no_gradient_step_message(
    model: OffPolicyAlgorithm, budget: int | None = None, length: float | None = None, who: str = "learn()"
) -> str:
    """
    The one message of a run without gradient steps: what the first one needs, what the buffer
    holds, and what to change. ``learning_starts`` and ``batch_size`` count episodes (unlike DQN's
    steps): a DQN user's ``learning_starts=1000`` would wait 25k steps on 25-step episodes.

    :param model: the algorithm (its ``batch_size``, ``learning_starts`` and replay buffer)
    :param budget: the joint steps a ``learn`` call is about to collect (``None``: it took them)
    :param length: joint steps per episode, where known (with ``budget``: the steps it would take)
    :param who: what took no gradient step, without ``budget`` (the command line: its run)
    :return: the message
    """
    first = max(model.batch_size, model.learning_starts)
    held = model.replay_buffer.size()
    if budget is None:
        start, advice = f"{who} took no gradient step:", ""
    else:
        made = f"about {int(budget // length)} episodes of {length:g} steps" if length else "too few episodes"
        start = f"learn({budget}) will likely take no gradient step: {budget} joint steps make {made}, and"
        advice = f" Raise total_timesteps to at least {math.ceil((first - held) * length)}, or" if length else ""
    return (
        f"{start} the first one needs {first} episodes in the replay buffer (max(batch_size="
        f"{model.batch_size}, learning_starts={model.learning_starts}), which count episodes, not steps as "
        f"in DQN; it holds {held}).{advice or ' Train for longer, or'} lower learning_starts or batch_size."
    )


def warn_if_budget_cannot_train(model: OffPolicyAlgorithm, budget: int, length: float | None) -> bool:
    """
    Warn (for the caller of ``learn``) when ``budget`` joint steps of ``length``-step episodes
    cannot fill the replay buffer up to the first gradient step.

    :param model: the algorithm
    :param budget: joint steps this ``learn`` call will collect
    :param length: joint steps per episode (``None``: unknown, and no warning before the steps)
    :return: whether it warned
    """
    missing = max(model.batch_size, model.learning_starts) - model.replay_buffer.size()
    if missing <= 0 or model.gradient_steps == 0 or length is None or budget // length >= missing:
        return False
    # stacklevel 4: past this function, EMIX.learn and its _learner_synced wrapper, to learn's caller.
    warnings.warn(no_gradient_step_message(model, budget, length), NoGradientStepWarning, stacklevel=4)
    return True


def warn_if_no_gradient_step(model: OffPolicyAlgorithm) -> None:
    """
    Warn (for the caller of ``learn``) that ``learn`` took no gradient step because the replay
    buffer never held enough episodes.

    :param model: the algorithm
    """
    if model.gradient_steps > 0 and model.replay_buffer.size() < max(model.batch_size, model.learning_starts):
        warnings.warn(no_gradient_step_message(model), NoGradientStepWarning, stacklevel=4)  # as above
