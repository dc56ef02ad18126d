"""The learner's rate: real transitions per second of a gradient step, where its time goes, one
thread against two, end to end at the SMAX presets, and JaxMARL's QMIX beside it in the same run.

    python benchmarks/learner_rate.py                                   # everything but JaxMARL (about 15 min)
    python benchmarks/learner_rate.py --jaxmarl ../jaxmarl --jaxmarl-python ../jaxvenv/bin/python
    python benchmarks/learner_rate.py --quick                           # a smoke run; writes nothing unless --out

**Learner**: on each task a buffer is filled by acting (``--fill-steps`` joint steps, learning off)
and shared by QMIX, TwinQMIX and EMIX (the presets' settings with the method's). At each batch
size the same ``--rounds`` batches go to every method, timed in turns (the order rotating), one
torch thread; a gradient step is sampling excluded, the optimizer included. Real transitions are
the team steps of the sampled episodes (no padding). EMIX / QMIX is the median of the per-batch
time ratios with a 95% bootstrap interval. QMIX and EMIX are also timed, in the same turns, on the
padded computation the learner did before its layout (``nn.GRU`` on the padded batch, the loss on
``[B, T]``, chunks of 8,192 padded agent-steps): the before/after of the layout in one process.
**Where the time goes**: exclusive wall time of each part of a gradient step at the preset's
batch, from shims around the functions that do the work.
**Threads**: the same steps with one and with two torch threads, in turns. **End to end**: joint
env steps per second of ``learn()`` at the SMAX 3m preset once learning runs, sequential and with
the learner process, 16 and 64 env copies.

**JaxMARL** (``--jaxmarl PATH``, a checkout of FLAIROx/JaxMARL; ``--jaxmarl-python``, an
interpreter with jax, flax, optax, flashbax and hydra): its ``baselines/QLearning/qmix_rnn.py`` run
as it is, at the paper's sizes (agent hidden 64, mixer embedding 32, hypernetwork 64) on SMAX 3m
with its ``ql_rnn_smax.yaml`` otherwise (16 envs, 128-step rollouts, 8 gradient steps of 32 x 128
transitions a rollout: 16 sampled transitions per env step), no evaluation during training. Its
whole loop is timed at two lengths (compile excluded: each program runs twice) and the rate taken
from the difference; its learner alone from the difference between 8 and 16 gradient steps a
rollout. Run with its default threads and pinned to one core.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parent))
from throughput import PartTimer, paired_ratio  # noqa: E402

import sb3_emix.loss  # noqa: E402
from sb3_emix import EMIX  # noqa: E402
from sb3_emix.agents import PackedGRU, RNNAgent  # noqa: E402
from sb3_emix.buffers import EpisodeBatch  # noqa: E402
from sb3_emix.loss import LossSettings, gradient_step  # noqa: E402
from sb3_emix.zoo.presets import METHODS, PRESETS, build_team_env  # noqa: E402

RESULTS = "benchmarks/results/learner_rate.json"
TASKS = ("smax-3m", "smax-10m_vs_11m", "simple_spread")
METHOD_NAMES = ("QMIX", "TwinQMIX", "EMIX")
BATCH_SIZES = (32, 64, 128, 256, 512)
PARTS = (
    "agent forward, online (GRU)",
    "agent forward, online (rest)",
    "agent forward, target (GRU)",
    "agent forward, target (rest)",
    "layout end to end",
    "online mixer",
    "target mixers",
    "surprise term",
    "backward (GRU)",
    "backward (rest)",
    "gradient clip and optimizer",
)


def settings_of(model: EMIX) -> LossSettings:
    """The loss settings a model's gradient steps read, from its public attributes."""
    return LossSettings(model.gamma, model.beta, model.max_grad_norm, model.target_update_interval)


def models_on_one_buffer(task: str, fill_steps: int, methods: tuple[str, ...]) -> dict[str, EMIX]:
    """
    One model per method on ``task``'s preset, all sampling one buffer filled by acting.

    :param task: preset name
    :param fill_steps: joint steps collected (learning off)
    :param methods: names of :data:`~sb3_emix.zoo.presets.METHODS`
    """
    preset = PRESETS[task]
    models = {}
    for name in methods:
        kwargs = {**preset["model_kwargs"], **METHODS[name], "learning_starts": 10**9}
        models[name] = EMIX("MlpPolicy", build_team_env(task), seed=0, device="cpu", **kwargs)
    first = models[methods[0]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "learn() takes no gradient step": collecting only is the point
        first.learn(fill_steps)
    for model in models.values():
        model.replay_buffer = first.replay_buffer
    return models


def real_transitions(batch: EpisodeBatch) -> float:
    """Team transitions of a batch's episodes, padding excluded."""
    return float(batch.mask.sum())


@contextmanager
def padded_computation() -> Iterator[None]:
    """
    The learner as it was before its layout, for a before/after in one process: ``nn.GRU`` on
    the padded batch, the loss on ``[B, T]``, chunks of 8,192 padded agent-steps.
    """
    saved = RNNAgent.q_values, EpisodeBatch.end_to_end, EpisodeBatch.chunks, sb3_emix.loss.MAX_ROWS_PER_CHUNK

    def padded_chunks(batch: EpisodeBatch, max_rows: int) -> Iterator[EpisodeBatch]:
        b, rows, n = batch.obs.shape[:3]
        per_chunk = max(1, max_rows // (rows * n))
        for start in range(0, b, per_chunk):
            yield EpisodeBatch(*(field[start : start + per_chunk] for field in batch))

    RNNAgent.q_values = lambda agent, obs, prev_actions, packed: agent(obs, prev_actions)[0]
    EpisodeBatch.end_to_end = lambda batch, *more: (batch, list(more))
    EpisodeBatch.chunks, sb3_emix.loss.MAX_ROWS_PER_CHUNK = padded_chunks, 8192
    try:
        yield
    finally:
        RNNAgent.q_values, EpisodeBatch.end_to_end, EpisodeBatch.chunks, sb3_emix.loss.MAX_ROWS_PER_CHUNK = saved


def time_steps_in_turns(
    models: dict[str, EMIX], batches: list[EpisodeBatch], baseline: tuple[str, ...] = ()
) -> dict[str, list[float]]:
    """
    Seconds of a gradient step of each model on each batch, in turns, the order rotating; one
    untimed warm-up step each first.

    :param models: by method
    :param batches: the batches, each given to every model
    :param baseline: methods also timed under :func:`padded_computation` (as ``"<method> padded"``)
    :return: by method, one time per batch
    """
    runs = [(name, False) for name in models] + [(name, True) for name in baseline]
    times: dict[str, list[float]] = {f"{name} padded" if padded else name: [] for name, padded in runs}
    for i, batch in enumerate([batches[0], *batches]):
        for name, padded in runs[i % len(runs) :] + runs[: i % len(runs)]:
            model = models[name]
            with padded_computation() if padded else nullcontext():
                start = time.perf_counter()
                gradient_step(model.policy, batch, settings_of(model), 1, lambda: None)
                seconds = time.perf_counter() - start
            if i:  # the first round warms up
                times[f"{name} padded" if padded else name].append(seconds)
    return times


def rate_rows(
    models: dict[str, EMIX], batch_sizes: list[int], rounds: int, baseline: tuple[str, ...] = ()
) -> list[dict[str, Any]]:
    """
    Real transitions per second of each method at each batch size.

    :param models: by method, sharing a buffer
    :param batch_sizes: episodes per batch
    :param rounds: batches per batch size
    :param baseline: methods also timed on the padded computation (:func:`padded_computation`)
    """
    buffer = next(iter(models.values())).replay_buffer
    rows = []
    for batch_size in batch_sizes:
        batches = [buffer.sample(batch_size) for _ in range(rounds)]
        times = time_steps_in_turns(models, batches, baseline)
        transitions = [real_transitions(b) for b in batches]
        row: dict[str, Any] = {
            "batch_size": batch_size,
            "real_share": float(np.mean([n / b.mask.numel() for n, b in zip(transitions, batches)])),
        }
        for name, seconds in times.items():
            row[f"{name}_ms"] = 1000 * statistics.median(seconds)
            row[f"{name}_per_s"] = statistics.median([n / s for n, s in zip(transitions, seconds)])
        if "EMIX" in times and "QMIX" in times:
            row["EMIX_over_QMIX"] = paired_ratio(times["EMIX"], times["QMIX"])
        for name in baseline:
            row[f"{name}_padded_over_packed"] = paired_ratio(times[f"{name} padded"], times[name])
        rows.append(row)
    return rows


def shim_gradient_step(timer: PartTimer, model: EMIX) -> None:
    """
    Install ``timer``'s shims on the parts of a gradient step (:data:`PARTS`).

    :param timer: collects the times
    :param model: the model whose steps are timed
    """
    policy = model.policy

    # The GRU runs inside q_values (a nested shim's time is taken off its caller's), and with
    # autograd off whichever agent it is: q_values, which sees the grad mode, says which.
    online = [False]
    q_values, gru_forward = RNNAgent.q_values, PackedGRU.forward
    timed_q = {True: timer.timed("agent forward, online (rest)", q_values)}
    timed_q[False] = timer.timed("agent forward, target (rest)", q_values)
    timed_gru = {True: timer.timed("agent forward, online (GRU)", gru_forward)}
    timed_gru[False] = timer.timed("agent forward, target (GRU)", gru_forward)

    def q_values_shim(*args: Any) -> Any:
        online[0] = th.is_grad_enabled()
        return timed_q[online[0]](*args)

    timer.replace(RNNAgent, "q_values", q_values_shim)
    timer.replace(PackedGRU, "forward", staticmethod(lambda *args: timed_gru[online[0]](*args)))
    timer.wrap(EpisodeBatch, "end_to_end", "layout end to end")
    timer.wrap(policy.mixer, "forward", "online mixer")
    timer.wrap(policy.mixer_targets, "forward", "target mixers")
    timer.wrap(sb3_emix.loss, "surprise_term", "surprise term")
    timer.wrap(th.Tensor, "backward", "backward (rest)")
    timer.replace(PackedGRU, "backward", staticmethod(timer.timed("backward (GRU)", PackedGRU.backward)))
    timer.wrap(th.nn.utils, "clip_grad_norm_", "gradient clip and optimizer")
    timer.wrap(policy.optimizer, "step", "gradient clip and optimizer")


def where_time_goes(model: EMIX, batch_size: int, rounds: int) -> dict[str, float]:
    """
    Milliseconds per gradient step in each part of :data:`PARTS`, sampling's among them, and
    ``"the rest"`` (statistics, gathers, ``zero_grad``, Python between the parts).

    :param model: a model with a filled buffer
    :param batch_size: episodes per batch
    :param rounds: gradient steps timed
    """
    timer = PartTimer((*PARTS, "sampling"))
    batches = [model.replay_buffer.sample(batch_size) for _ in range(rounds)]
    gradient_step(model.policy, batches[0], settings_of(model), 1, lambda: None)
    shim_gradient_step(timer, model)
    try:
        sample = timer.timed("sampling", model.replay_buffer.sample)
        start = time.perf_counter()
        for batch in batches:
            sample(batch_size)
            gradient_step(model.policy, batch, settings_of(model), 1, lambda: None)
        wall = time.perf_counter() - start
    finally:
        timer.restore()
    ms = {part: 1000 * seconds / rounds for part, seconds in timer.seconds.items()}
    ms["the rest"] = 1000 * wall / rounds - sum(ms.values())
    return ms


def thread_rows(models: dict[str, EMIX], batch_size: int, rounds: int) -> dict[str, dict[str, float]]:
    """
    Real transitions per second with one and with two torch threads, in turns on the same batches.

    :param models: by method
    :param batch_size: episodes per batch
    :param rounds: batches
    """
    buffer = next(iter(models.values())).replay_buffer
    batches = [buffer.sample(batch_size) for _ in range(rounds)]
    out: dict[str, dict[str, float]] = {}
    for name, model in models.items():
        per_s: dict[int, list[float]] = {1: [], 2: []}
        for i, batch in enumerate(batches):
            for threads in (1, 2) if i % 2 else (2, 1):
                th.set_num_threads(threads)
                start = time.perf_counter()
                gradient_step(model.policy, batch, settings_of(model), 1, lambda: None)
                per_s[threads].append(real_transitions(batch) / (time.perf_counter() - start))
        th.set_num_threads(1)
        out[name] = {f"{threads}_thread_per_s": statistics.median(v[1:]) for threads, v in per_s.items()}
    return out


def end_to_end(task: str, method: str, n_envs: int, overlap: bool, warm_steps: int, steps: int) -> float:
    """
    Joint env steps per second of ``learn()`` at ``task``'s preset once learning runs.

    :param task: an SMAX preset
    :param method: a name of :data:`~sb3_emix.zoo.presets.METHODS`
    :param n_envs: SMAX copies
    :param overlap: gradient steps in the learner process
    :param warm_steps: joint steps before the timed window (the buffer fills, the learner starts)
    :param steps: joint steps timed
    """
    kwargs = {**PRESETS[task]["model_kwargs"], **METHODS[method], "overlap_learning": overlap}
    model = EMIX("MlpPolicy", build_team_env(task, n_envs=n_envs), seed=0, device="cpu", **kwargs)
    model.learn(warm_steps)
    before, start = model.num_timesteps, time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return (model.num_timesteps - before) / (time.perf_counter() - start)


def jaxmarl(checkout: str, python: str, one_core: bool, short: int, long: int) -> dict[str, Any]:
    """
    JaxMARL's QMIX on SMAX 3m: its whole loop's env steps/s and transitions/s, its learner alone.

    :param checkout: JaxMARL's repository root
    :param python: an interpreter with JaxMARL's dependencies
    :param one_core: pin it to one core (and XLA to one thread)
    :param short: TOTAL_TIMESTEPS of the shorter program (learning starts at 65,536 steps: the
        buffer's 32 rollouts a copy)
    :param long: TOTAL_TIMESTEPS of the longer program
    """
    env = dict(os.environ)
    worker = str(Path(__file__).with_name("jaxmarl_qmix.py"))
    command = [python, worker, checkout, "--runs", f"{short}:8,{long}:8,{long}:16"]
    if one_core:
        env["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
        command = ["taskset", "-c", "0", *command]
    result = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    if result.returncode:
        raise RuntimeError(f"JaxMARL's run failed: {result.stderr.strip().splitlines()[-1:]}")
    return jaxmarl_rates(json.loads(result.stdout.strip().splitlines()[-1]), one_core)


def jaxmarl_rates(record: dict[str, Any], one_core: bool) -> dict[str, Any]:
    """
    JaxMARL's rates from its three programs' seconds (``jaxmarl_qmix.py``'s record): the whole
    loop's from the two lengths at 8 gradient steps a rollout, the learner's from 8 against 16.

    :param record: the worker's JSON record (its ``runs`` and ``config``)
    :param one_core: whether it ran pinned to one core (kept in the result)
    """
    short_run, long_run, more = record["runs"]
    per_s = (long_run["timesteps"] - short_run["timesteps"]) / (long_run["s"] - short_run["s"])
    config = record["config"]
    sampled = config["BUFFER_BATCH_SIZE"] * config["NUM_STEPS"]  # transitions of one gradient step
    ratio = long_run["epochs"] * sampled / (config["NUM_ENVS"] * config["NUM_STEPS"])
    learner_step_s = (more["s"] - long_run["s"]) / (more["grad_steps"] - long_run["grad_steps"])
    return {
        "one_core": one_core,
        "whole_loop_env_steps_per_s": per_s,
        "whole_loop_transitions_per_s": per_s * ratio,
        "sampled_per_env_step": ratio,
        "learner_ms": 1000 * learner_step_s,
        "learner_transitions_per_s": sampled / learner_step_s,
        "jax": record["jax"],
        "runs": record["runs"],
    }


def print_tables(results: dict[str, Any]) -> None:
    """Print every table of a results dict (as written to JSON)."""
    for task, rows in results["learner"].items():
        print(f"\n{task}: real transitions per second of a gradient step (one thread; ms in brackets)")
        methods = [m for m in (*METHOD_NAMES, "QMIX padded", "EMIX padded") if f"{m}_per_s" in rows[0]]
        print("| batch | real share | " + " | ".join(methods) + " | EMIX / QMIX time [95% CI] |")
        print("|---:|---:|" + "---:|" * len(methods) + "---|")
        for row in rows:
            cells = [f"{row[f'{m}_per_s']:,.0f} ({row[f'{m}_ms']:.1f})" for m in methods]
            ratio = row.get("EMIX_over_QMIX")
            ci = f"{ratio['median']:.2f} [{ratio['ci95'][0]:.2f}, {ratio['ci95'][1]:.2f}]" if ratio else "-"
            print(f"| {row['batch_size']} | {row['real_share']:.2f} | " + " | ".join(cells) + f" | {ci} |")
        for name in ("QMIX", "EMIX"):
            gains = [row[f"{name}_padded_over_packed"]["median"] for row in rows if f"{name}_padded_over_packed" in row]
            if gains:
                print(f"{name}: padded time / packed time by batch size: " + ", ".join(f"{g:.2f}" for g in gains))
    for key, parts in results.get("where_time_goes", {}).items():
        total = sum(parts.values())
        print(f"\n{key}: ms per gradient step, {total:.1f} in all")
        for part, ms in parts.items():
            print(f"| {part} | {ms:.2f} | {100 * ms / total:.0f}% |")
    for task, methods in results.get("threads", {}).items():
        print(f"\n{task}: one thread against two (real transitions/s)")
        for name, row in methods.items():
            print(f"| {name} | {row['1_thread_per_s']:,.0f} | {row['2_thread_per_s']:,.0f} |")
    if results.get("end_to_end"):
        print("\nend to end: joint env steps/s of learn() at the preset")
        for row in results["end_to_end"]:
            mode = "learner process" if row["overlap"] else "sequential"
            print(
                f"| {row['task']} | {row['method']} | {row['n_envs']} copies | {mode} | {row['env_steps_per_s']:,.0f} |"
            )
    for row in results.get("jaxmarl", []):
        print(
            f"\nJaxMARL QMIX ({'one core' if row['one_core'] else 'default threads'}): whole loop "
            f"{row['whole_loop_env_steps_per_s']:,.0f} env steps/s = {row['whole_loop_transitions_per_s']:,.0f} "
            f"sampled transitions/s; learner alone {row['learner_ms']:.1f} ms a step = "
            f"{row['learner_transitions_per_s']:,.0f} transitions/s"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--methods", nargs="+", default=list(METHOD_NAMES))
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=list(BATCH_SIZES))
    parser.add_argument("--fill-steps", type=int, default=30_000)
    parser.add_argument("--rounds", type=int, default=7, help="batches per batch size")
    parser.add_argument("--no-end-to-end", action="store_true")
    parser.add_argument("--end-to-end-steps", type=int, default=30_000)
    parser.add_argument("--jaxmarl", help="a JaxMARL checkout (FLAIROx/JaxMARL) to run beside ours")
    parser.add_argument("--jaxmarl-python", default=sys.executable)
    parser.add_argument("--quick", action="store_true", help="a smoke run: small everything, nothing written")
    parser.add_argument("--out", help=f"JSON output (default {RESULTS}; none for --quick)")
    args = parser.parse_args()
    if args.quick:
        args.tasks, args.batch_sizes, args.fill_steps, args.rounds = ["simple_spread"], [32, 64], 3000, 3
        args.no_end_to_end = True
    th.set_num_threads(1)
    results: dict[str, Any] = {
        "machine": {"cpu": platform.processor() or platform.machine(), "torch": th.__version__},
        "load_before": os.getloadavg(),
        "learner": {},
        "where_time_goes": {},
        "threads": {},
        "end_to_end": [],
        "jaxmarl": [],
    }
    out = args.out or (None if args.quick else RESULTS)

    def save() -> None:  # after each section: a long run that fails late keeps what it measured
        if out:
            Path(out).write_text(json.dumps({**results, "load_after": os.getloadavg()}, indent=1) + "\n")

    if args.jaxmarl:
        short, long = (70_000, 90_000) if args.quick else (2048 * 40, 2048 * 100)
        for one_core in (False, True):
            results["jaxmarl"].append(jaxmarl(args.jaxmarl, args.jaxmarl_python, one_core, short, long))
        save()
    for task in args.tasks:
        models = models_on_one_buffer(task, args.fill_steps, tuple(args.methods))
        baseline = tuple(name for name in ("QMIX", "EMIX") if name in models)
        results["learner"][task] = rate_rows(models, args.batch_sizes, args.rounds, baseline)
        preset_batch = PRESETS[task]["model_kwargs"].get("batch_size", 32)
        for name in ("QMIX", "EMIX"):
            if name in models:
                results["where_time_goes"][f"{task} {name} batch {preset_batch}"] = where_time_goes(
                    models[name], preset_batch, args.rounds
                )
        results["threads"][task] = thread_rows(models, preset_batch, args.rounds)
        save()
    if not args.no_end_to_end:
        for n_envs in (16, 64):
            for overlap in (False, True):
                for method in ("QMIX", "EMIX"):
                    per_s = end_to_end("smax-3m", method, n_envs, overlap, 20_000, args.end_to_end_steps)
                    row = {"task": "smax-3m", "method": method, "n_envs": n_envs, "overlap": overlap}
                    results["end_to_end"].append({**row, "env_steps_per_s": per_s})
                    save()
    results["load_after"] = os.getloadavg()
    print_tables(results)
    if out:
        save()
        print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
