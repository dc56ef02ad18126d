"""The learner's gradient step in fp32, under bf16 autocast, and through ``torch.compile``.

    python benchmarks/learner_variants.py                  # simple_spread; a few minutes; writes JSON
    python benchmarks/learner_variants.py --task smax-3m   # SMAX 3m's longer episodes (the smax extra)
    python benchmarks/learner_variants.py --quick          # a smoke run; writes nothing unless --out

On one fixed batch (B=32 episodes of the preset's task; simple_spread: N=3, T=25) and fixed
weights, for EMIX's defaults and the QMIX setting, at the preset's other settings:
milliseconds per forward + backward (median; sampling and the optimizer step excluded, they do
not change between variants), and each variant's error against fp32 on that batch: relative
error of the loss, and of the whole gradient (L2 norm of the difference over the L2 norm of the
fp32 gradient, and their cosine). ``torch.compile`` is also charged its compile time (the first
call), set against the gradient steps of one run of the preset (its timesteps at its cadence;
simple_spread: 100k steps, one gradient step per 25-step episode, 4000 steps).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch as th
from stable_baselines3.common.type_aliases import TrainFrequencyUnit

from sb3_emix import EMIX
from sb3_emix.zoo.presets import METHODS, PRESETS, build_team_env

RESULTS = "benchmarks/results/learner_variants.json"
METHOD_SETTINGS: dict[str, dict[str, Any]] = {"EMIX": {}, "QMIX": METHODS["QMIX"]}


def results_path(task: str) -> str:
    """
    The default JSON output of ``task`` (simple_spread's keeps the plain name).

    :param task: preset name
    """
    return RESULTS if task == "simple_spread" else RESULTS.replace(".json", f"_{task}.json")


def fixed_batch_model(task: str, settings: dict[str, Any]) -> tuple[EMIX, Any]:
    """
    A model on the preset's env with 40 episodes collected, and one batch of 32 drawn from them.

    :param task: preset name
    :param settings: EMIX arguments of the method, over the preset's
    :return: the model and the batch
    """
    kwargs = {**PRESETS[task]["model_kwargs"], **settings, "learning_starts": 10**9}
    model = EMIX("MlpPolicy", build_team_env(task), seed=0, device="cpu", **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "learn() takes no gradient step": collecting only is the point
        while model.replay_buffer.size() < 40:
            model.learn(1000, reset_num_timesteps=False)
    return model, model.replay_buffer.sample(32)


def gradient_steps_per_run(model: EMIX, task: str) -> float:
    """
    The gradient steps of one run of the preset: its timesteps at its cadence.

    :param model: the model (its cadence, and its buffer's episodes for their mean length)
    :param task: preset name
    """
    freq = model.train_freq
    if freq.unit == TrainFrequencyUnit.STEP:
        # SB3 counts a VecEnv step (every copy's) as one step of train_freq.
        rounds = PRESETS[task]["timesteps"] / (freq.frequency * model.n_envs)
    else:
        buffer = model.replay_buffer
        episode_length = float(buffer.lengths[: buffer.size()].mean())  # the rest is room to grow into
        rounds = PRESETS[task]["timesteps"] / episode_length / freq.frequency
    return rounds * model.gradient_steps


def gradient(model: EMIX, batch: Any, loss_fn: Callable[..., Any], autocast: bool) -> tuple[float, th.Tensor]:
    """
    The loss and the flat gradient of one forward + backward.

    :param model: the model (its weights are not changed)
    :param batch: the episodes
    :param loss_fn: ``model.loss`` or a compiled version of it
    :param autocast: run the forward under bf16 autocast (weights and gradients stay fp32)
    :return: the loss and the gradient over ``model.policy.online_parameters``
    """
    model.policy.optimizer.zero_grad(set_to_none=True)
    with th.autocast("cpu", dtype=th.bfloat16, enabled=autocast):
        loss, _ = loss_fn(batch)
    loss.backward()
    grads = [p.grad.flatten() for p in model.policy.online_parameters if p.grad is not None]
    return float(loss.detach()), th.cat(grads).clone()


def times_in_turns(runs: dict[str, Callable[[], Any]], repeats: int) -> dict[str, float]:
    """
    Median wall milliseconds of each call, timed in turns (one of each per round, after two
    warm-up rounds), so that a change in the machine's load falls on every variant alike.

    :param runs: the calls to time, by name
    :param repeats: rounds
    :return: the median milliseconds by name
    """
    for _ in range(2):
        for run in runs.values():
            run()
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            start = time.perf_counter()
            run()
            times[name].append(time.perf_counter() - start)
    return {name: 1000 * statistics.median(values) for name, values in times.items()}


def measure(task: str, settings: dict[str, Any], repeats: int) -> dict[str, Any]:
    """
    fp32, bf16 autocast and ``torch.compile`` on one fixed batch, timed in turns.

    :param task: preset name
    :param settings: EMIX arguments of the method
    :param repeats: timed gradient computations per variant
    :return: per variant: ms, loss error, gradient error and cosine (and compile seconds)
    """
    model, batch = fixed_batch_model(task, settings)
    steps_per_run = gradient_steps_per_run(model, task)
    ref_loss, ref_grad = gradient(model, batch, model.loss, autocast=False)
    out: dict[str, Any] = {"fp32": {}}
    runs = {"fp32": lambda: gradient(model, batch, model.loss, False)}

    def errors(loss: float, grad: th.Tensor) -> dict[str, float]:
        return {
            "loss_rel_error": abs(loss - ref_loss) / abs(ref_loss),
            "grad_rel_error": float((grad - ref_grad).norm() / ref_grad.norm()),
            "grad_cosine": float(th.nn.functional.cosine_similarity(grad, ref_grad, dim=0)),
        }

    try:
        out["bf16 autocast"] = errors(*gradient(model, batch, model.loss, True))
        runs["bf16 autocast"] = lambda: gradient(model, batch, model.loss, True)
    except RuntimeError as error:  # an op without a bf16 CPU kernel
        out["bf16 autocast"] = {"error": str(error).splitlines()[0]}
    try:
        compiled = th.compile(model.loss)
        start = time.perf_counter()
        gradient(model, batch, compiled, False)
        out["torch.compile"] = {
            "compile_s": time.perf_counter() - start,
            "gradient_steps_per_run": steps_per_run,
            **errors(*gradient(model, batch, compiled, False)),
        }
        runs["torch.compile"] = lambda: gradient(model, batch, compiled, False)
    except Exception as error:  # noqa: BLE001 - any compiler failure is a result to report
        out["torch.compile"] = {"error": f"{type(error).__name__}: {str(error).splitlines()[0]}"}
    for name, ms in times_in_turns(runs, repeats).items():
        out[name] = {"ms": ms, **out[name]}
    if "ms" in out["torch.compile"]:
        compiled_row = out["torch.compile"]
        saved_s = steps_per_run * (out["fp32"]["ms"] - compiled_row["ms"]) / 1000
        compiled_row["net_saving_per_run_s"] = saved_s - compiled_row["compile_s"]
    return out


def main() -> None:
    """Measure every variant for both methods, print a table and write the JSON file."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="simple_spread", help="preset whose env and settings give the batch")
    parser.add_argument("--repeats", type=int, default=20, help="timed gradient computations per variant")
    parser.add_argument("--quick", action="store_true", help="3 repeats, to check the script runs")
    parser.add_argument("--out", help=f"JSON output (default {RESULTS}, or its _<task> name; with --quick, none)")
    args = parser.parse_args()
    if args.task not in PRESETS:
        parser.error(f"unknown preset {args.task!r}; the presets are: {', '.join(PRESETS)}")
    th.set_num_threads(1)
    repeats = 3 if args.quick else args.repeats
    results: dict[str, Any] = {
        "machine": {"cpu": platform.processor() or platform.machine(), "torch": th.__version__},
        "task": args.task,
        "repeats": repeats,
        "methods": {name: measure(args.task, settings, repeats) for name, settings in METHOD_SETTINGS.items()},
    }
    print("| method | variant | ms (forward + backward) | loss rel. error | grad rel. error | grad cosine | note |")
    print("| --- | --- | ---: | ---: | ---: | ---: | --- |")
    for method, variants in results["methods"].items():
        for variant, row in variants.items():
            if "error" in row:
                print(f"| {method} | {variant} | | | | | fails: {row['error']} |")
                continue
            note = ""
            if "compile_s" in row:
                saving, steps = row["net_saving_per_run_s"], row["gradient_steps_per_run"]
                note = f"compile {row['compile_s']:.1f} s; net saving over a run ({steps:,.0f} steps) {saving:.0f} s"
            cells = [f"{row[k]:.2e}" if k in row else "" for k in ("loss_rel_error", "grad_rel_error")]
            cosine = f"{row['grad_cosine']:.5f}" if "grad_cosine" in row else ""
            print(f"| {method} | {variant} | {row['ms']:.1f} | {cells[0]} | {cells[1]} | {cosine} | {note} |")
    if args.quick and args.out is None:
        return
    out = Path(args.out or results_path(args.task))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
