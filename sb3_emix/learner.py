"""The learner process of ``overlap_learning``: gradient steps on a second core, beside the env.

A thread is not enough: the learner's many small torch ops per step need the GIL between kernels,
and so does the pure-Python env, so they would take turns. A process has its own interpreter.
The policy's parameters and buffers live in shared memory, so both processes see one copy of
the weights: the learner receives each round's batches (drawn in the main process, in order)
and sends back only the round's statistics (each one's mean over its steps), which the main
process records under the same ``train/`` keys as a sequential run.

The optimizer's state is in one place at a time. It goes to the learner with the first round
after the main process last had it, and comes back before the main process reads or changes it
(``save``, ``get_parameters``, ``set_parameters``, ``train``, the end of ``learn()``).
"""

from __future__ import annotations

import copy
import functools
import signal
import traceback
import weakref
from collections.abc import Iterable
from typing import Any, NamedTuple

import numpy as np
import torch as th
import torch.multiprocessing as mp

from sb3_emix.agents import RNNAgent
from sb3_emix.buffers import EpisodeBatch
from sb3_emix.loss import LossSettings, gradient_step, mean_statistics
from sb3_emix.policies import EMIXPolicy
from sb3_emix.utils import reuse_freed_memory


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


def _serve(connection: Any, policy: EMIXPolicy, threads: int) -> None:
    """
    The learner process: take rounds of gradient steps on ``policy`` (in shared memory) on request.

    :param connection: its end of the pipe to the main process
    :param policy: the policy, its parameters in shared memory
    :param threads: torch threads to use (the main process's)
    """
    # Ctrl-C is the main process's to handle: it waits for the round in progress to finish.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    th.set_num_threads(threads)
    reuse_freed_memory()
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
        batches, learning_rates, settings, n_updates, optimizer_state = args
        done = []  # one entry per optimizer step taken
        try:
            if optimizer_state is not None:
                policy.optimizer.load_state_dict(to_torch(optimizer_state))
            for group, learning_rate in zip(policy.optimizer.param_groups, learning_rates):
                group["lr"] = learning_rate
            count = functools.partial(done.append, 1)
            batches, settings = to_torch(batches), LossSettings(*settings)
            logs = [gradient_step(policy, batch, settings, n_updates + i, count) for i, batch in enumerate(batches)]
            connection.send(("done", len(done), mean_statistics(logs)))
        except BaseException as error:  # sent to the main process, which raises it
            details = "".join(traceback.format_exception(error))
            try:
                connection.send(("error", error, len(done), details))
            except Exception:  # the exception itself does not pickle
                connection.send(("error", None, len(done), details))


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
    A learner process for one policy: one round of gradient steps at a time, started by
    :meth:`~LearnerProcess.start` and waited for by :meth:`~LearnerProcess.join`.

    Starting it moves the policy's parameters and buffers into shared memory (in place: every
    reference to them stays valid). The process is spawned, not forked, so a script using it
    needs the usual ``if __name__ == "__main__":`` guard.

    :param policy: the policy it trains
    """

    def __init__(self, policy: EMIXPolicy) -> None:
        policy.share_memory()
        context = mp.get_context("spawn")
        self._connection, child = context.Pipe()
        self._process = context.Process(
            target=_serve,
            args=(child, policy, th.get_num_threads()),
            name="sb3-emix-learner",
            daemon=True,
        )
        self._process.start()
        child.close()
        self._running = False
        # Ends the process when its owner is garbage collected (and at exit: it is a daemon).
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
        batches: list[EpisodeBatch],
        settings: LossSettings,
        learning_rates: list[float],
        n_updates: int,
        optimizer_state: dict[str, Any] | None = None,
    ) -> None:
        """
        Start a round of one gradient step per batch.

        :param batches: the round's batches, in order
        :param settings: the algorithm's settings as they are now
        :param learning_rates: each optimizer parameter group's learning rate
        :param n_updates: gradient steps taken so far, for error messages
        :param optimizer_state: the optimizer state dict to load first, or ``None`` to keep the learner's
        """
        state = None if optimizer_state is None else to_numpy(optimizer_state)
        request = ("steps", to_numpy(batches), learning_rates, tuple(settings), n_updates, state)
        self._connection.send(request)
        self._running = True

    def join(self) -> RoundResult:
        """
        Wait for the round in progress, if any.

        :return: what the round did (empty when none was running)
        """
        if not self._running:
            return RoundResult({}, 0, None)
        self._running = False
        reply = self._receive()
        if reply[0] == "done":
            return RoundResult(reply[2], reply[1], None)
        _, error, n_done, details = reply
        if error is None:
            error = LearnerError(f"The learner process raised:\n{details}")
        return RoundResult({}, n_done, error)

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


class RoundResult(NamedTuple):
    """
    What one round of gradient steps in the learner process did.

    :param statistics: the round's statistics, each one's mean over its steps
        (:func:`~sb3_emix.loss.mean_statistics`; empty when the round raised or none ran)
    :param n_done: gradient steps taken (those before the error, when it raised)
    :param error: what the round raised, or ``None``
    """

    statistics: dict[str, float]
    n_done: int
    error: BaseException | None


def check_device(device: th.device) -> None:
    """
    Refuse ``overlap_learning`` on a device other than the CPU.

    :param device: the model's device
    """
    if device.type != "cpu":
        raise ValueError(
            f"overlap_learning=True runs the gradient steps in a second process that shares the weights "
            f"in CPU memory, so it needs device='cpu' (this model is on {device}). Set "
            "model.overlap_learning = False to train on this device."
        )


class OverlapLearning:
    """
    Everything ``overlap_learning`` adds to an algorithm: the learner process, the acting copy
    of the agent, and where the optimizer's state is.

    The optimizer's state is in one place at a time: it goes to the learner with the first round
    after the main process last had it, and :meth:`wait` with ``take_optimizer=True`` brings it
    back before the main process reads or changes it.

    :param policy: the policy trained in the learner process
    """

    def __init__(self, policy: EMIXPolicy) -> None:
        self.policy = policy
        # Acting uses the agent's weights as they were when the round in progress started.
        self.actor: RNNAgent = copy.deepcopy(policy.agent).requires_grad_(False).eval()
        self.process: LearnerProcess | None = None
        # Whether the optimizer's state is the learner process's (newer than policy.optimizer's).
        self.holds_optimizer = False

    def start_round(self, batches: Iterable[EpisodeBatch], settings: LossSettings, n_updates: int) -> None:
        """
        Start a round of one gradient step per batch in the learner process (call after
        :meth:`wait`). A process that died since the last round is replaced, unless it held the
        newest optimizer state, which is lost with it: then this raises. The acting copy takes
        the agent's weights as they are now, so the run does not depend on how the processes
        are scheduled.

        :param batches: the round's batches, drawn in order (after the dead process check)
        :param settings: the algorithm's settings as they are now
        :param n_updates: gradient steps taken so far
        """
        if self.process is not None and not self.process.alive:
            error, lost = self.process.died(), self.holds_optimizer
            self.process, self.holds_optimizer = None, False
            if lost:
                raise error
        batches = list(batches)
        self.actor.load_state_dict(self.policy.agent.state_dict())
        if self.process is None:
            self.process = LearnerProcess(self.policy)
        learning_rates = [group["lr"] for group in self.policy.optimizer.param_groups]
        state = None if self.holds_optimizer else self.policy.optimizer.state_dict()
        self.process.start(batches, settings, learning_rates, n_updates, state)
        self.holds_optimizer = True

    def wait(self, take_optimizer: bool = False) -> RoundResult:
        """
        Wait for the round in progress, if any.

        :param take_optimizer: also bring the optimizer's state back into ``policy.optimizer``
            (for saving, loading or training in the main process)
        :return: what the round did
        """
        if self.process is None:
            return RoundResult({}, 0, None)
        try:
            result = self.process.join()
            take = take_optimizer and self.holds_optimizer and result.error is None
            state = self.process.optimizer_state() if take else None
        except LearnerError:
            # It died: its optimizer state went with it, and the next round starts a new one.
            self.process, self.holds_optimizer = None, False
            raise
        if state is not None:
            self.policy.optimizer.load_state_dict(state)
            self.holds_optimizer = False
        return result

    @property
    def busy(self) -> bool:
        """Whether a round is in progress."""
        return self.process is not None and self.process.busy
