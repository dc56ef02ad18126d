"""Throughput and memory of sb3_emix on this machine: one command, a table and a JSON file.

    python benchmarks/throughput.py                 # about 10 minutes; writes benchmarks/results/throughput.json
    python benchmarks/throughput.py --quick         # a smoke run (under a minute); writes nothing unless --out
    python benchmarks/throughput.py --smax          # SMAX 3m's table only (needs the smax extra; about 15 minutes)

Every figure is the median over ``--repeats`` runs; ratios are computed from figures measured
in the same invocation. Memory figures come from separate processes (peak RSS is per process).
The per-episode breakdown times the package's own methods through shims installed by
this script for the measurement and removed after it; the package itself is not changed.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from functools import wraps
from pathlib import Path
from typing import Any, TypedDict

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger

import sb3_emix.loss
from sb3_emix import EMIX
from sb3_emix.buffers import EpisodeAccumulator
from sb3_emix.zoo.presets import METHODS, build_team_env

TASKS = {"simple_spread": "simple_spread", "lbf": "lbf-8x8-2p-2f-coop"}
# The committed figures (docs/performance.md quotes them); only a full run replaces them.
RESULTS = "benchmarks/results/throughput.json"
SMAX_RESULTS = "benchmarks/results/throughput_smax.json"
# SMAX's table: env copies, and the two cadences (the paper's: one gradient step per episode).
SMAX_N_ENVS = (1, 8, 16, 64)
SMAX_CADENCES: dict[str, dict[str, Any]] = {
    "paper": {"train_freq": (1, "episode"), "gradient_steps": 1},
    "jaxmarl": {"train_freq": (128, "step"), "gradient_steps": 8},  # qmix_rnn_smax.yaml's
}
# Where an episode's wall time goes, in the order of the loop (docs/performance.md defines each).
PARTS = ("env", "acting", "storing", "sampling", "forward", "backward", "optimizer", "logging")
# The breakdown's methods: QMIX as in METHODS, EMIX with EMIX's own defaults (whatever they are now).
BREAKDOWN_METHODS: dict[str, dict[str, Any]] = {"QMIX": METHODS["QMIX"], "EMIX (defaults)": {}}
# The learner table's methods (measured in turns): EMIX's defaults first, as the ratio is theirs.
LEARNER_METHODS: dict[str, dict[str, Any]] = {
    "EMIX (defaults)": {},
    **{method: settings for method, settings in METHODS.items() if method != "EMIX"},
}
# Env copies of the acting table, in-process and with num_cpus=2.
N_ENVS = (1, 2, 4, 8)


def median_of(repeats: int, measure: Callable[..., float], *args: Any, **kwargs: Any) -> float:
    """
    Median of ``repeats`` calls of ``measure(*args, **kwargs)``.

    :param repeats: number of measurements
    :param measure: returns one figure
    :param args: positional arguments for ``measure``
    :param kwargs: keyword arguments for ``measure``
    """
    return statistics.median(measure(*args, **kwargs) for _ in range(repeats))


def env_only(task: str, steps: int, n_envs: int = 1, num_cpus: int = 0) -> float:
    """
    Joint steps per second of the team VecEnv with uniformly random valid actions.

    :param task: preset name
    :param steps: joint steps to time (each VecEnv step counts ``n_envs``, as in ``num_timesteps``)
    :param n_envs: env copies stepped together
    :param num_cpus: worker processes for the copies (0: in this process)
    """
    env = build_team_env(task, n_envs=n_envs, num_cpus=num_cpus)
    env.seed(0)
    obs = env.reset()
    rng = np.random.default_rng(0)
    # One step first: a jitted env (SMAX) compiles its step there, which is not its speed.
    obs, _, _, _ = env.step((rng.random(obs["action_mask"].shape) * obs["action_mask"]).argmax(-1))
    vec_steps = max(1, steps // n_envs)
    start = time.perf_counter()
    for _ in range(vec_steps):
        # argmax of noise over the available actions is a uniform valid action
        noise = rng.random(obs["action_mask"].shape) * obs["action_mask"]
        obs, _, _, _ = env.step(noise.argmax(-1))
    rate = vec_steps * n_envs / (time.perf_counter() - start)
    env.close()
    return rate


def model_for(task: str, n_envs: int | None = None, num_cpus: int = 0, **kwargs: Any) -> EMIX:
    """
    An EMIX model with the paper's defaults on ``task``.

    :param task: preset name
    :param n_envs: env copies (``None``: the preset's, else 1)
    :param num_cpus: worker processes for the copies of a ParallelEnv
    :param kwargs: EMIX arguments to override
    """
    env = build_team_env(task, n_envs=n_envs, num_cpus=num_cpus)
    return EMIX("MlpPolicy", env, seed=0, device="cpu", **kwargs)


def acting_only(task: str, steps: int, n_envs: int = 1, num_cpus: int = 0) -> float:
    """
    Joint steps per second with the policy acting (epsilon-greedy) and no learning.

    :param task: preset name
    :param steps: joint steps to time
    :param n_envs: env copies, acted on with one batched forward per VecEnv step
    :param num_cpus: worker processes for the copies (0: in this process)
    """
    # No gradient steps (rather than an unreachable learning_starts, which learn() warns about).
    model = model_for(task, gradient_steps=0, n_envs=n_envs, num_cpus=num_cpus)
    model.learn(200)
    before = model.num_timesteps
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    # With several copies learn() may overshoot by up to n_envs - 1 steps: count what it took.
    rate = (model.num_timesteps - before) / (time.perf_counter() - start)
    model.env.close()  # ends the worker processes of num_cpus > 1
    return rate


def fill_buffer(model: EMIX, chunk: int) -> None:
    """
    Collect (with learning off) until the replay buffer holds a batch.

    :param model: a model whose ``learning_starts`` keeps it from training
    :param chunk: joint steps per ``learn`` call
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "learn() will take no gradient step": collecting only is the point
        while model.replay_buffer.size() < model.batch_size:
            model.learn(chunk, reset_num_timesteps=False)  # learn(n, reset_num_timesteps=False): n more steps


def training(task: str, steps: int, **kwargs: Any) -> float:
    """
    Joint steps per second of ``learn()`` once the buffer holds a batch (no evaluation).

    :param task: preset name
    :param steps: joint steps to time
    :param kwargs: EMIX arguments (the cadence: ``train_freq``, ``gradient_steps``; the method; ``overlap_learning``)
    """
    model = model_for(task, **kwargs)
    model.learning_starts = 10**9
    fill_buffer(model, 100)
    model.learning_starts = model.batch_size
    if model.overlap_learning:
        # The learner process starts once per model (learner_start_s below), not once per round.
        start_learner(model)
    before, start = model.num_timesteps, time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    # With several copies learn() may overshoot by up to n_envs - 1 steps: count what it took.
    return (model.num_timesteps - before) / (time.perf_counter() - start)


def start_learner(model: EMIX) -> float:
    """
    Start ``model``'s learner process (``overlap_learning``) with one round of one gradient step.

    :param model: a model with ``overlap_learning=True`` and a batch in its replay buffer
    :return: seconds until that round was back (the process's start included)
    """
    start = time.perf_counter()
    model.train(1, model.batch_size)
    model.get_parameters()  # waits for the round in flight
    return time.perf_counter() - start


def learner_start_s(task: str) -> float:
    """
    Seconds from starting a learner process to the end of its first gradient step.

    :param task: preset name
    """
    model = model_for(task, overlap_learning=True, learning_starts=10**9)
    fill_buffer(model, 100)
    return start_learner(model)


def learner_times(task: str, methods: dict[str, dict[str, Any]], repeats: int) -> dict[str, list[float]]:
    """
    Milliseconds of each gradient step on 32 episodes, sampling included, for several methods
    measured in turns: one step of each per round, the order rotating between rounds, so that
    the machine's drift and a method's place in the process fall alike on all of them (measured
    one after another, a model measured after others ran up to 1.5x slower).

    :param task: preset name
    :param methods: method name -> settings (beta, n_target_mixers, mixer, surprise_update)
    :param repeats: rounds (gradient steps per method)
    :return: method -> one time per round, in round order
    """
    models = {}
    for method, settings in methods.items():
        models[method] = model = model_for(task, learning_starts=10**9, **settings)
        fill_buffer(model, 200)
        for _ in range(3):
            model.train(1, model.batch_size)
    times: dict[str, list[float]] = {method: [] for method in methods}
    names = list(methods)
    for round_ in range(repeats):
        shift = round_ % len(names)
        for method in names[shift:] + names[:shift]:
            start = time.perf_counter()
            models[method].train(1, models[method].batch_size)
            times[method].append(1000 * (time.perf_counter() - start))
    return times


def paired_ratio(numerator: list[float], denominator: list[float], seed: int = 0) -> dict[str, Any]:
    """
    Median of the per-round ratios of two methods' learner times, with a 95% bootstrap interval
    (rounds resampled).

    :param numerator: one time per round
    :param denominator: the other method's time in the same rounds
    :param seed: the resampling's seed
    :return: ``{"median": ..., "ci95": [low, high], "rounds": n}``
    """
    ratios = np.asarray(numerator) / np.asarray(denominator)
    rng = np.random.default_rng(seed)
    medians = np.median(rng.choice(ratios, (10_000, len(ratios))), axis=1)
    low, high = np.percentile(medians, [2.5, 97.5])
    return {"median": float(np.median(ratios)), "ci95": [float(low), float(high)], "rounds": len(ratios)}


class PartTimer:
    """
    Exclusive wall time per part of :data:`PARTS`, from shims around the methods that do the work.

    A shimmed call nested in another (``logger.record`` inside ``_on_step``) is taken off its
    caller's time, so the parts never overlap and their sum never exceeds the wall time.
    """

    def __init__(self, parts: Sequence[str] = PARTS) -> None:
        """
        :param parts: the names of the parts
        """
        self.seconds = dict.fromkeys(parts, 0.0)
        self.calls = dict.fromkeys(parts, 0)
        # Time spent in shimmed calls nested in each open shimmed call, innermost last.
        self._nested: list[float] = []
        self._undo: list[Callable[[], None]] = []

    def timed(self, part: str, function: Callable[..., Any]) -> Callable[..., Any]:
        """
        ``function`` with its exclusive time added to ``part``.

        :param part: one of :data:`PARTS`
        :param function: the callable to time
        """

        @wraps(function)
        def shim(*args: Any, **kwargs: Any) -> Any:
            self._nested.append(0.0)
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - start
                self.seconds[part] += elapsed - self._nested.pop()
                self.calls[part] += 1
                if self._nested:
                    self._nested[-1] += elapsed

        return shim

    def wrap(self, owner: Any, name: str, part: str) -> None:
        """
        Replace ``owner.name`` by its timed version until :meth:`restore`.

        :param owner: an instance (its bound method is wrapped), a class (for objects that
            ``learn()`` creates itself: the accumulator, the logger, the callback) or a module
        :param name: the attribute
        :param part: one of :data:`PARTS`
        """
        own = vars(owner)
        had_own, raw = name in own, own.get(name)
        setattr(owner, name, self.timed(part, getattr(owner, name)))
        # An inherited attribute is restored by deleting the shadowing one, not by copying it down.
        self._undo.append((lambda: setattr(owner, name, raw)) if had_own else (lambda: delattr(owner, name)))

    def replace(self, owner: Any, name: str, value: Any) -> None:
        """
        Set ``owner.name`` to ``value`` until :meth:`restore` (for a shim :meth:`wrap` cannot
        make, such as an autograd Function's static method).

        :param owner: the class or module
        :param name: the attribute
        :param value: what it holds meanwhile
        """
        raw = vars(owner)[name]
        setattr(owner, name, value)
        self._undo.append(lambda: setattr(owner, name, raw))

    def restore(self) -> None:
        """Put every wrapped attribute back as it was."""
        while self._undo:
            self._undo.pop()()


def shim_training(timer: PartTimer, model: EMIX) -> None:
    """
    Install ``timer``'s shims on what one episode of ``learn()`` spends its time in.

    :param timer: collects the times
    :param model: the model about to ``learn``
    """
    timer.wrap(model.env, "step", "env")  # VecMonitor over the team VecEnv over SuperSuit
    timer.wrap(model, "_obs_tensors", "acting")
    timer.wrap(model.policy, "act", "acting")
    timer.wrap(model, "_on_step", "acting")  # the epsilon schedule (its logger.record goes to logging)
    timer.wrap(EpisodeAccumulator, "add", "storing")  # the buffer builds its accumulator
    timer.wrap(model.replay_buffer, "add_episode", "storing")
    timer.wrap(model.replay_buffer, "sample", "sampling")  # indexing, padding, collating to tensors
    timer.wrap(sb3_emix.loss, "emix_loss", "forward")  # looked up in sb3_emix.loss at each gradient step
    timer.wrap(th.Tensor, "backward", "backward")
    timer.wrap(model.policy.optimizer, "zero_grad", "optimizer")
    timer.wrap(th.nn.utils, "clip_grad_norm_", "optimizer")  # looked up on th.nn.utils at each call
    timer.wrap(model.policy.optimizer, "step", "optimizer")
    for name in ("record", "dump"):
        timer.wrap(Logger, name, "logging")
    timer.wrap(model, "dump_logs", "logging")
    timer.wrap(model, "_update_info_buffer", "logging")
    for name in ("on_step", "update_locals", "on_rollout_start", "on_rollout_end"):
        timer.wrap(BaseCallback, name, "logging")


class Breakdown(TypedDict):
    """Where the wall time of an episode of ``learn()`` goes (ms per collected episode)."""

    settings: dict[str, Any]  # as the model holds them: beta, n_target_mixers, surprise_update, mixer
    episodes: int  # episodes collected in the timed window
    gradient_steps: int  # gradient steps taken in it
    steps_per_s: float  # joint steps per second of the window, shims included
    wall_ms: float  # wall time of the window per episode
    ms: dict[str, float]  # each of PARTS, and "other" = wall_ms minus their sum


def breakdown(task: str, settings: dict[str, Any], episodes: int, repeats: int, batch_size: int = 32) -> Breakdown:
    """
    Milliseconds per episode in each part of :data:`PARTS` while training at the default
    cadence (one gradient step per collected episode, 5000-episode buffer), once the buffer
    holds a batch; of ``repeats`` windows the one with the median wall time.

    :param task: preset name
    :param settings: EMIX arguments (``{}``: EMIX's defaults)
    :param episodes: episodes per timed window
    :param repeats: timed windows
    :param batch_size: episodes per gradient step (32, the paper's; smaller only in tests)
    """
    model = model_for(task, batch_size=batch_size, learning_starts=batch_size, **settings)
    # Fill the buffer up to the first batch without training (and without learn()'s warning about it).
    gradient_steps, model.gradient_steps = model.gradient_steps, 0
    while model.replay_buffer.size() < batch_size:
        model.learn(100, reset_num_timesteps=False)
    model.gradient_steps = gradient_steps
    length = float(np.mean([info["l"] for info in model.ep_info_buffer]))
    model.learn(int(2 * length), reset_num_timesteps=False)  # warm-up: the first gradient steps
    windows = []
    for _ in range(repeats):
        timer = PartTimer()
        episodes_before, updates_before = model.n_episodes, model.n_updates
        steps_before = model.num_timesteps
        shim_training(timer, model)
        try:
            start = time.perf_counter()
            model.learn(int(episodes * length), reset_num_timesteps=False)
            wall = time.perf_counter() - start
        finally:
            timer.restore()
        n = model.n_episodes - episodes_before
        ms = {part: 1000 * seconds / n for part, seconds in timer.seconds.items()}
        ms["other"] = 1000 * wall / n - sum(ms.values())
        windows.append(
            Breakdown(
                settings={
                    "beta": model.beta,
                    "n_target_mixers": model.n_target_mixers,
                    # The surprise term's reading matters only where there is a surprise term.
                    "surprise_update": model.surprise_update if model.beta > 0 else None,
                    "mixer": model.mixer,
                },
                episodes=n,
                gradient_steps=model.n_updates - updates_before,
                steps_per_s=(model.num_timesteps - steps_before) / wall,
                wall_ms=1000 * wall / n,
                ms=ms,
            )
        )
    model.env.close()
    return sorted(windows, key=lambda window: window["wall_ms"])[len(windows) // 2]


def acting_table(task: str, steps: int, repeats: int) -> list[dict[str, Any]]:
    """
    Env-only and acting joint steps per second for each of :data:`N_ENVS`, in this process and
    with ``num_cpus=2``.

    :param task: preset name
    :param steps: joint steps per figure
    :param repeats: repeats per figure (median)
    """
    rows = []
    for num_cpus in (0, 2):
        for n_envs in N_ENVS:
            used = min(num_cpus, n_envs)  # SuperSuit's cap; 0 or 1 worker means in this process
            row = {"n_envs": n_envs, "num_cpus": num_cpus, "worker_processes": used if used > 1 else 0}
            for key, measure in (("env_only_sps", env_only), ("acting_sps", acting_only)):
                row[key] = median_of(repeats, measure, task, steps, n_envs, num_cpus)
                # Free the closed worker pools here: a pool still awaiting collection when the next
                # one forks is inherited, and its __del__ in that child fails ("can only test a
                # child process").
                gc.collect()
            rows.append(row)
    return rows


def memory(task: str, steps: int, threads: int, mmap_threshold: int | None = None) -> dict[str, float]:
    """
    Peak RSS and replay-buffer bytes after ``steps`` collected steps with the default buffer
    (5000 episodes) and default training, measured in a fresh process.

    :param task: preset name
    :param steps: joint steps to collect (and train on)
    :param threads: torch threads in that process
    :param mmap_threshold: glibc ``MALLOC_MMAP_THRESHOLD_`` for that process (``None``: glibc's
        default, whose threshold grows after large frees so later activations stay on the heap)
    """
    code = f"""
import json, resource, torch
torch.set_num_threads({threads})
from sb3_emix import EMIX
from sb3_emix.zoo.presets import make_env
model = EMIX("MlpPolicy", make_env({task!r}), seed=0, device="cpu")
model.learn({steps})
buffer = model.replay_buffer
print(json.dumps({{"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "buffer_mb": buffer.nbytes() / 2**20, "episodes": buffer.size(),
                  "buffer_capacity": buffer.buffer_size, "updates": model.n_updates}}))
"""
    env = dict(os.environ)
    if mmap_threshold is not None:
        env["MALLOC_MMAP_THRESHOLD_"] = str(mmap_threshold)
    run = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, env=env)
    return json.loads(run.stdout.strip().splitlines()[-1])


def machine_record(threads: int) -> dict[str, Any]:
    """
    What the figures were measured on, with the load averages before.

    :param threads: torch threads
    """
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "torch": th.__version__,
        "torch_threads": threads,
        # 1-, 5- and 15-minute load averages: a figure is only as quiet as the machine was.
        "load_average_before": os.getloadavg(),
    }


def smax_compile_s(n_envs: int) -> float:
    """
    Seconds from building SMAX 3m's env to the end of its first step: tracing and compiling
    its reset and step, measured in a fresh process (JAX caches compilations per process).

    :param n_envs: env copies
    """
    code = f"""
import time
start = time.perf_counter()
import numpy as np
from sb3_emix.zoo.presets import build_team_env
env = build_team_env("smax-3m", n_envs={n_envs})
obs = env.reset()
env.step((np.random.default_rng(0).random(obs["action_mask"].shape) * obs["action_mask"]).argmax(-1))
print(time.perf_counter() - start)
"""
    run = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return float(run.stdout.strip().splitlines()[-1])


def smax_table(repeats: int, scale: float) -> dict[str, Any]:
    """
    SMAX 3m: env only, acting and training joint steps/s by env copies, at the paper's and
    JaxMARL's cadences, with and without ``overlap_learning``, and the compile time.

    :param repeats: measurements per figure (median)
    :param scale: budget factor (0.1 with ``--quick``)
    """
    task, steps = "smax-3m", int(20_000 * scale)
    rows = []
    for n_envs in SMAX_N_ENVS:
        # Fewer steps for one copy: each of its steps is a separate JAX call.
        budget = max(n_envs * 16, steps // (8 if n_envs == 1 else 1))
        row: dict[str, Any] = {"n_envs": n_envs}
        row["env_only_sps"] = median_of(repeats, env_only, task, budget, n_envs)
        row["acting_sps"] = median_of(repeats, acting_only, task, budget, n_envs)
        for name, cadence in SMAX_CADENCES.items():
            for overlap in (False, True):
                key = f"train_{name}_{'overlap' if overlap else 'sequential'}_sps"
                row[key] = median_of(
                    repeats, training, task, budget, n_envs=n_envs, overlap_learning=overlap, **cadence
                )
        rows.append(row)
        print(f"smax n_envs {n_envs}: {json.dumps(row)}", flush=True)
    return {"task": task, "rows": rows, "compile_s": {n: smax_compile_s(n) for n in (1, 16)}}


def main() -> None:
    """Run every measurement, print the table and write the JSON file."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3, help="repeats per figure (median)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--quick", action="store_true", help="tiny budgets, to check the script runs")
    parser.add_argument(
        "--out", help=f"JSON output file (default {RESULTS}; with --quick, none: smoke figures must not replace it)"
    )
    parser.add_argument("--smax", action="store_true", help=f"SMAX 3m's table only, into {SMAX_RESULTS}")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    scale = 0.1 if args.quick else 1.0
    if args.smax:
        smax_main(args, scale)
        return
    env_steps, act_steps, train_steps = int(5000 * scale), int(3000 * scale), int(2500 * scale)
    results: dict[str, Any] = {
        "machine": machine_record(args.threads),
        "repeats": args.repeats,
        "tasks": {},
    }
    for name, task in TASKS.items():
        row: dict[str, Any] = {}
        row["env_only_sps"] = median_of(args.repeats, env_only, task, env_steps)
        row["acting_sps"] = median_of(args.repeats, acting_only, task, act_steps)
        row["train_every_4_episodes_sps"] = median_of(
            args.repeats, training, task, train_steps, train_freq=(4, "episode")
        )
        # Issue 9's targets: the paper's cadence, EMIX's defaults and the QMIX setting, with the
        # gradient steps in the learner process (overlap_learning) and without, and with four env
        # copies (still one gradient step per collected episode).
        for method, settings in TARGET_METHODS.items():
            for overlap in (False, True):
                key = f"train_{method}_{'overlap' if overlap else 'sequential'}_sps"
                row[key] = median_of(args.repeats, training, task, train_steps, overlap_learning=overlap, **settings)
            row[f"train_{method}_overlap_n_envs_4_sps"] = median_of(
                args.repeats, training, task, train_steps, overlap_learning=True, n_envs=4, **settings
            )
        # EMIX's target row is its defaults at the default cadence: the same measurement.
        row["train_default_sps"] = row["train_EMIX_sequential_sps"]
        row["train_default_over_env_only"] = row["train_default_sps"] / row["env_only_sps"]
        row["learner_start_s"] = median_of(args.repeats, learner_start_s, task)
        times = learner_times(task, LEARNER_METHODS, max(5, int(60 * scale)))
        row["learner_ms"] = {method: statistics.median(values) for method, values in times.items()}
        row["learner_ratio_EMIX_QMIX"] = paired_ratio(times["EMIX (defaults)"], times["QMIX"])
        results["tasks"][name] = row
        print(f"{name}: {json.dumps(row)}", flush=True)
    # Issue 9: where an episode's time goes at the paper's cadence, and acting over env copies.
    episodes = 3 if args.quick else 200
    results["breakdown"] = {
        "task": "simple_spread",
        "methods": {
            method: breakdown("simple_spread", settings, episodes, args.repeats)
            for method, settings in BREAKDOWN_METHODS.items()
        },
    }
    print(f"breakdown: {json.dumps(results['breakdown'])}", flush=True)
    results["acting_by_n_envs"] = {
        "task": "simple_spread",
        "rows": acting_table("simple_spread", act_steps, args.repeats),
    }
    print(f"acting_by_n_envs: {json.dumps(results['acting_by_n_envs'])}", flush=True)
    steps = int(25_000 * scale)
    results["memory"] = {
        "simple_spread": memory("simple_spread", steps, args.threads),
        "rware-tiny-2ag": memory("rware-tiny-2ag", steps, args.threads),
        "rware-tiny-2ag, MALLOC_MMAP_THRESHOLD_=131072": memory("rware-tiny-2ag", steps, args.threads, 131072),
    }
    results["memory_peak_rss_self_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    results["machine"]["load_average_after"] = os.getloadavg()

    print_table(results)
    if args.out is None and args.quick:
        print("\n--quick: no JSON file written (pass --out to keep these figures)")
        return
    out = Path(args.out or RESULTS)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"\nwrote {out}")


def smax_main(args: argparse.Namespace, scale: float) -> None:
    """``--smax``: measure SMAX's table, print it and write its JSON file."""
    results = {"machine": machine_record(args.threads), "repeats": args.repeats}
    results["smax"] = smax_table(args.repeats, scale)
    results["machine"]["load_average_after"] = os.getloadavg()
    print_smax_table(results)
    if args.out is None and args.quick:
        print("\n--quick: no JSON file written (pass --out to keep these figures)")
        return
    out = Path(args.out or SMAX_RESULTS)
    out.write_text(json.dumps(results, indent=2))
    print(f"\nwrote {out}")


def print_smax_table(results: dict[str, Any]) -> None:
    """
    Print SMAX's table as Markdown.

    :param results: what :func:`smax_main` measured
    """
    machine = results["machine"]
    print(f"\nSMAX 3m, joint env steps/s (median of {results['repeats']}; load {machine['load_average_before']})\n")
    columns = ["env_only_sps", "acting_sps"] + [
        f"train_{c}_{mode}_sps" for c in SMAX_CADENCES for mode in ("sequential", "overlap")
    ]
    print("| copies | " + " | ".join(c.removesuffix("_sps") for c in columns) + " |")
    print("|---:|" + "---:|" * len(columns))
    for row in results["smax"]["rows"]:
        print(f"| {row['n_envs']} | " + " | ".join(f"{row[c]:,.0f}" for c in columns) + " |")
    compile_s = results["smax"]["compile_s"]
    print(
        "\ncompile (env built to first step, fresh process): "
        + ", ".join(f"{n} copies {v:.1f} s" for n, v in compile_s.items())
    )


# The two settings with speed targets (docs/changelog.md): EMIX with no arguments, and QMIX.
TARGET_METHODS: dict[str, dict[str, Any]] = {"EMIX": {}, "QMIX": METHODS["QMIX"]}


def print_table(results: dict[str, Any]) -> None:
    """
    Print the results as Markdown tables.

    :param results: what :func:`main` measured
    """
    machine = results["machine"]
    loads = f"before {machine['load_average_before']}, after {machine['load_average_after']}"
    print(f"\nload average (1, 5, 15 min): {loads}")
    print(
        "\n| task | env only (steps/s) | acting (steps/s) | train, 1 step/episode | train, 1 step/4 episodes "
        "| train / env only | learner EMIX (ms) | learner QMIX (ms) | learner TwinQMIX (ms) | learner VDN (ms) "
        "| EMIX / QMIX, paired [95% CI] |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for name, row in results["tasks"].items():
        learner, ratio = row["learner_ms"], row["learner_ratio_EMIX_QMIX"]
        print(
            f"| {name} | {row['env_only_sps']:.0f} | {row['acting_sps']:.0f} | {row['train_default_sps']:.0f} "
            f"| {row['train_every_4_episodes_sps']:.0f} | {row['train_default_over_env_only']:.2f} "
            f"| {learner['EMIX (defaults)']:.1f} | {learner['QMIX']:.1f} | {learner['TwinQMIX']:.1f} "
            f"| {learner['VDN']:.1f} | {ratio['median']:.2f} [{ratio['ci95'][0]:.2f}, {ratio['ci95'][1]:.2f}] |"
        )
    print(
        "\n| task | method | env only (steps/s) | train, sequential (steps/s) | train, overlap_learning (steps/s) "
        "| overlap / sequential | overlap / env only | overlap, n_envs=4 (steps/s) | learner start (s) |"
    )
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, row in results["tasks"].items():
        for method in TARGET_METHODS:
            sequential, overlap = row[f"train_{method}_sequential_sps"], row[f"train_{method}_overlap_sps"]
            print(
                f"| {name} | {method} | {row['env_only_sps']:.0f} | {sequential:.0f} | {overlap:.0f} "
                f"| {overlap / sequential:.2f} | {overlap / row['env_only_sps']:.2f} "
                f"| {row[f'train_{method}_overlap_n_envs_4_sps']:.0f} | {row['learner_start_s']:.1f} |"
            )
    breakdown_of = results["breakdown"]
    print(
        f"\n{breakdown_of['task']}, ms per collected episode (one gradient step each):\n"
        f"| method | {' | '.join(PARTS)} | other | wall | steps/s |"
    )
    print("| --- |" + " ---: |" * (len(PARTS) + 3))
    for method, row in breakdown_of["methods"].items():
        parts = " | ".join(f"{row['ms'][part]:.2f}" for part in (*PARTS, "other"))
        print(f"| {method} | {parts} | {row['wall_ms']:.2f} | {row['steps_per_s']:.0f} |")
    print(
        f"\n{results['acting_by_n_envs']['task']}, joint steps/s over env copies:\n"
        "| n_envs | num_cpus | worker processes | env only | acting | acting / env only |"
    )
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")
    for row in results["acting_by_n_envs"]["rows"]:
        print(
            f"| {row['n_envs']} | {row['num_cpus']} | {row['worker_processes']} | {row['env_only_sps']:.0f} "
            f"| {row['acting_sps']:.0f} | {row['acting_sps'] / row['env_only_sps']:.2f} |"
        )
    print("\n| memory run | collected episodes | buffer (MB) | peak RSS (MB) | gradient steps |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for task, mem in results["memory"].items():
        print(
            f"| {task} (buffer {mem['buffer_capacity']} episodes) | {mem['episodes']} | {mem['buffer_mb']:.1f} "
            f"| {mem['peak_rss_mb']:.0f} | {mem['updates']} |"
        )


if __name__ == "__main__":
    main()
