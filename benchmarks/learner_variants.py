"""The learner's gradient step in fp32, under bf16 autocast, and through ``torch.compile``.

    python benchmarks/learner_variants.py            # a few minutes; prints a table, writes JSON
    python benchmarks/learner_variants.py --quick    # a smoke run; writes nothing unless --out

On one fixed batch (B=32 episodes of simple_spread, N=3, T=25) and fixed weights, for EMIX's
defaults and the QMIX setting: milliseconds per forward + backward (median; sampling and the
optimizer step excluded, they do not change between variants), and each variant's error
against fp32 on that batch: relative error of the loss, and of the whole gradient (L2 norm of
the difference over the L2 norm of the fp32 gradient, and their cosine). ``torch.compile`` is
also charged its compile time (the first call), set against a 100k-step run at the paper's
cadence (one gradient step per 25-step episode: 4000 steps).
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

from sb3_emix import EMIX
from sb3_emix.presets import METHODS, make_env

RESULTS = "benchmarks/results/learner_variants.json"
METHOD_SETTINGS: dict[str, dict[str, Any]] = {"EMIX": {}, "QMIX": METHODS["QMIX"]}
STEPS_IN_100K = 100_000 // 25


def fixed_batch_model(settings: dict[str, Any]) -> tuple[EMIX, Any]:
    """
    A model on simple_spread with 40 episodes collected, and one batch of 32 drawn from them.

    :param settings: EMIX arguments of the method
    :return: the model and the batch
    """
    model = EMIX("MlpPolicy", make_env("simple_spread"), seed=0, device="cpu", learning_starts=10**9, **settings)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "learn() takes no gradient step": collecting only is the point
        model.learn(40 * 25)
    return model, model.replay_buffer.sample(32)


def gradient(model: EMIX, batch: Any, loss_fn: Callable[..., Any], autocast: bool) -> tuple[float, th.Tensor]:
    """
    The loss and the flat gradient of one forward + backward.

    :param model: the model (its weights are not changed)
    :param batch: the episodes
    :param loss_fn: ``model._loss`` or a compiled version of it
    :param autocast: run the forward under bf16 autocast (weights and gradients stay fp32)
    :return: the loss and the gradient over ``model.policy.online_parameters``
    """
    model.policy.optimizer.zero_grad(set_to_none=True)
    with th.autocast("cpu", dtype=th.bfloat16, enabled=autocast):
        loss, _ = loss_fn(batch)
    loss.backward()
    grads = [p.grad.flatten() for p in model.policy.online_parameters if p.grad is not None]
    return float(loss.detach()), th.cat(grads).clone()


def time_ms(run: Callable[[], Any], repeats: int) -> float:
    """
    Median wall milliseconds of ``run()`` after two warm-up calls.

    :param run: the call to time
    :param repeats: timed calls
    """
    run()
    run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def measure(settings: dict[str, Any], repeats: int) -> dict[str, Any]:
    """
    fp32, bf16 autocast and ``torch.compile`` on one fixed batch.

    :param settings: EMIX arguments of the method
    :param repeats: timed gradient computations per variant
    :return: per variant: ms, loss error, gradient error and cosine (and compile seconds)
    """
    model, batch = fixed_batch_model(settings)
    ref_loss, ref_grad = gradient(model, batch, model._loss, autocast=False)
    out: dict[str, Any] = {}

    def errors(loss: float, grad: th.Tensor) -> dict[str, float]:
        return {
            "loss_rel_error": abs(loss - ref_loss) / abs(ref_loss),
            "grad_rel_error": float((grad - ref_grad).norm() / ref_grad.norm()),
            "grad_cosine": float(th.nn.functional.cosine_similarity(grad, ref_grad, dim=0)),
        }

    out["fp32"] = {"ms": time_ms(lambda: gradient(model, batch, model._loss, False), repeats)}
    try:
        out["bf16 autocast"] = {
            "ms": time_ms(lambda: gradient(model, batch, model._loss, True), repeats),
            **errors(*gradient(model, batch, model._loss, True)),
        }
    except RuntimeError as error:  # an op without a bf16 CPU kernel
        out["bf16 autocast"] = {"error": str(error).splitlines()[0]}
    try:
        compiled = th.compile(model._loss)
        start = time.perf_counter()
        gradient(model, batch, compiled, False)
        compile_s = time.perf_counter() - start
        ms = time_ms(lambda: gradient(model, batch, compiled, False), repeats)
        saved_s = STEPS_IN_100K * (out["fp32"]["ms"] - ms) / 1000
        out["torch.compile"] = {
            "ms": ms,
            "compile_s": compile_s,
            "net_saving_in_100k_steps_s": saved_s - compile_s,
            **errors(*gradient(model, batch, compiled, False)),
        }
    except Exception as error:  # noqa: BLE001 - any compiler failure is a result to report
        out["torch.compile"] = {"error": f"{type(error).__name__}: {str(error).splitlines()[0]}"}
    return out


def main() -> None:
    """Measure every variant for both methods, print a table and write the JSON file."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=20, help="timed gradient computations per variant")
    parser.add_argument("--quick", action="store_true", help="3 repeats, to check the script runs")
    parser.add_argument("--out", help=f"JSON output (default {RESULTS}; with --quick, none)")
    args = parser.parse_args()
    th.set_num_threads(1)
    repeats = 3 if args.quick else args.repeats
    results: dict[str, Any] = {
        "machine": {"cpu": platform.processor() or platform.machine(), "torch": th.__version__},
        "repeats": repeats,
        "methods": {name: measure(settings, repeats) for name, settings in METHOD_SETTINGS.items()},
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
                saving = row["net_saving_in_100k_steps_s"]
                note = f"compile {row['compile_s']:.1f} s; net saving over a 100k-step run {saving:.0f} s"
            cells = [f"{row[k]:.2e}" if k in row else "" for k in ("loss_rel_error", "grad_rel_error")]
            cosine = f"{row['grad_cosine']:.5f}" if "grad_cosine" in row else ""
            print(f"| {method} | {variant} | {row['ms']:.1f} | {cells[0]} | {cells[1]} | {cosine} | {note} |")
    if args.quick and args.out is None:
        return
    out = Path(args.out or RESULTS)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
