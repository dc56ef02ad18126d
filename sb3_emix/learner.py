"""The learner process of ``overlap_learning``: gradient steps on a second core, beside the env.

A thread was not enough (docs/benchmarks.md, issue 9): the learner's thousand small torch ops
per step need the GIL between kernels, and so does the pure-Python env, so they took turns. A
process has its own interpreter. The policy's parameters and buffers live in shared memory, so
both processes see one copy of the weights: the learner receives each round's batches (drawn in
the main process, in order) and sends back only its logs.

The optimizer's state is in one place at a time. It goes to the learner with the first round
after the main process last had it, and comes back before the main process reads or changes it
(``save``, ``get_parameters``, ``set_parameters``, ``train``, the end of ``learn()``).
"""

from __future__ import annotations

import signal
import traceback
import weakref
from typing import Any

import numpy as np
import torch as th
import torch.multiprocessing as mp

from sb3_emix.buffers import EpisodeBatch
from sb3_emix.policies import EMIXPolicy

# What the learner's copy of the algorithm holds: everything _gradient_steps and _loss read.
LEARNER_ATTRIBUTES = ("gamma", "beta", "max_grad_norm")


def to_numpy(value: Any) -> Any:
    """
    ``value`` with every tensor replaced by a numpy array, for sending through a pipe: torch
    would otherwise move each tensor into a new shared-memory segment.

    :param value: tensors, possibly inside dicts, lists and tuples (``EpisodeBatch`` included)
    :return: the same structure with numpy arrays
    """
    if isinstance(value, th.Tensor):
        return value.detach().cpu().numpy()
    if isinstance(value, dict):
        return {key: to_numpy(item) for key, item in value.items()}
    if isinstance(value, EpisodeBatch):
        return EpisodeBatch(*(to_numpy(item) for item in value))
    if isinstance(value, list | tuple):
        return type(value)(to_numpy(item) for item in value)
    return value


def to_torch(value: Any) -> Any:
    """
    The inverse of :func:`to_numpy`.

    :param value: numpy arrays, possibly inside dicts, lists and tuples
    :return: the same structure with tensors
    """
    if isinstance(value, np.ndarray):
        return th.from_numpy(value)
    if isinstance(value, dict):
        return {key: to_torch(item) for key, item in value.items()}
    if isinstance(value, EpisodeBatch):
        return EpisodeBatch(*(to_torch(item) for item in value))
    if isinstance(value, list | tuple):
        return type(value)(to_torch(item) for item in value)
    return value


class LearnerError(RuntimeError):
    """The learner process died, or raised an exception that could not be sent back as it was."""


def _serve(connection: Any, algorithm_class: type, policy: EMIXPolicy, threads: int) -> None:
    """
    The learner process: take rounds of gradient steps on ``policy`` (in shared memory) on request.

    :param connection: its end of the pipe to the main process
    :param algorithm_class: the algorithm's class, whose ``_gradient_steps`` and ``_loss`` run here
    :param policy: the policy, its parameters in shared memory
    :param threads: torch threads to use (the main process's)
    """
    # Ctrl-C is the main process's to handle: it waits for the round in progress to finish.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    th.set_num_threads(threads)
    # The algorithm's own methods, on an instance holding only what they read.
    learner = object.__new__(algorithm_class)
    learner.policy = policy
    policy.set_training_mode(True)
    while True:
        try:
            request, *args = connection.recv()
        except EOFError:  # the main process has gone
            return
        if request == "stop":
            return
        if request == "optimizer":
            connection.send(to_numpy(policy.optimizer.state_dict()))
            continue
        batches, learning_rates, attributes, n_updates, optimizer_state = args
        learner.__dict__.update(attributes, _n_updates=n_updates)
        try:
            if optimizer_state is not None:
                policy.optimizer.load_state_dict(to_torch(optimizer_state))
            for group, learning_rate in zip(policy.optimizer.param_groups, learning_rates):
                group["lr"] = learning_rate
            logs = learner._gradient_steps(to_torch(batches))
            connection.send(("done", logs))
        except BaseException as error:  # sent to the main process, which raises it
            details = "".join(traceback.format_exception(error))
            try:
                connection.send(("error", error, learner._n_updates - n_updates, details))
            except Exception:  # the exception itself does not pickle
                connection.send(("error", None, learner._n_updates - n_updates, details))


def _stop(process: Any, connection: Any) -> None:
    """Ask the learner process to end, and end it if it does not."""
    try:
        connection.send(("stop",))
    except (OSError, ValueError):
        pass
    process.join(timeout=5)
    if process.is_alive():
        process.kill()
    connection.close()


class LearnerProcess:
    """
    A learner process for one algorithm instance (``overlap_learning``): one round of gradient
    steps at a time, started by :meth:`start` and waited for by :meth:`join`.

    Starting it moves the policy's parameters and buffers into shared memory (in place: every
    reference to them stays valid). The process is spawned, not forked, so a script using it
    needs the usual ``if __name__ == "__main__":`` guard.

    :param algorithm: the algorithm (an :class:`~sb3_emix.EMIX`); its class's ``_gradient_steps``
        and ``_loss`` run in the process, with its policy and :data:`LEARNER_ATTRIBUTES`
    """

    def __init__(self, algorithm: Any) -> None:
        policy = algorithm.policy
        policy.share_memory()
        context = mp.get_context("spawn")
        self._connection, child = context.Pipe()
        self._process = context.Process(
            target=_serve,
            args=(child, type(algorithm), policy, th.get_num_threads()),
            name="sb3-emix-learner",
            daemon=True,
        )
        self._process.start()
        child.close()
        self._running = False
        # Ends the process when the algorithm is garbage collected (and at exit: it is a daemon).
        self._finalizer = weakref.finalize(self, _stop, self._process, self._connection)

    def died(self) -> LearnerError:
        """
        End what is left of a learner process that has died, and describe what was lost.

        :return: the error to raise
        """
        self._process.join(timeout=5)
        code = self._process.exitcode
        self.close()
        return LearnerError(
            f"The learner process of overlap_learning ended unexpectedly (exit code {code}; a negative code is "
            "the signal that killed it, e.g. -9 when the system ran out of memory). A round in progress may have "
            "updated part of the weights, and the optimizer's state is the one it had when the process last "
            "received it. Load the last checkpoint to continue, or use overlap_learning=False."
        )

    def _receive(self) -> Any:
        try:
            return self._connection.recv()
        except (EOFError, OSError):
            raise self.died() from None

    def start(
        self,
        algorithm: Any,
        batches: list[EpisodeBatch],
        optimizer_state: dict[str, Any] | None = None,
    ) -> None:
        """
        Start a round of one gradient step per batch, with the algorithm's settings as they are now
        (:data:`LEARNER_ATTRIBUTES`, the learning rates, the update count for error messages).

        :param algorithm: the algorithm the process was started for
        :param batches: the round's batches, in order
        :param optimizer_state: the optimizer state dict to load first, or ``None`` to keep the learner's
        """
        attributes = {name: getattr(algorithm, name) for name in LEARNER_ATTRIBUTES}
        learning_rates = [group["lr"] for group in algorithm.policy.optimizer.param_groups]
        state = None if optimizer_state is None else to_numpy(optimizer_state)
        request = ("steps", to_numpy(batches), learning_rates, attributes, algorithm._n_updates, state)
        self._connection.send(request)
        self._running = True

    def join(self) -> tuple[list[dict[str, float]], int, BaseException | None]:
        """
        Wait for the round in progress, if any.

        :return: each step's logs, the number of steps taken, and what the round raised (``None``
            if it finished; the logs are then empty, the steps those before the error)
        """
        if not self._running:
            return [], 0, None
        self._running = False
        reply = self._receive()
        if reply[0] == "done":
            return reply[1], len(reply[1]), None
        _, error, n_done, details = reply
        return [], n_done, error if error is not None else LearnerError(f"The learner process raised:\n{details}")

    def optimizer_state(self) -> dict[str, Any]:
        """The learner's optimizer state dict (call after :meth:`join`)."""
        try:
            self._connection.send(("optimizer",))
        except OSError:
            raise self.died() from None
        return to_torch(self._receive())

    @property
    def busy(self) -> bool:
        """Whether a round was started and not yet joined."""
        return self._running

    @property
    def alive(self) -> bool:
        """Whether the process is running."""
        return self._finalizer.alive and self._process.is_alive()

    def close(self) -> None:
        """End the process."""
        self._finalizer()
