"""EMIX at JaxMARL's default cadence: 8 env copies, one gradient step per 8 collected episodes.

    python benchmarks/cadence.py                      # 500k steps, EMIX's defaults (about 5 min)
    python benchmarks/cadence.py --method QMIX        # the QMIX setting
    python benchmarks/cadence.py --timesteps 20000    # a smoke run; writes nothing unless --out

simple_spread with local_ratio 0.5 (JaxMARL's MPE setting; 25-step episodes here, 26 there) and
gamma 0.9 (JaxMARL's QMIX on MPE), everything else the package's defaults, the gradient steps in a
learner process where the machine has two cores (the main job's default). Prints and writes the
joint steps per second of ``learn()`` and the greedy team return (summed over agents) over 20
episodes of a separate env at the end, with the load averages before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch as th
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_emix import EMIX, make_team_vec_env
from sb3_emix.envs import simple_spread
from sb3_emix.zoo.presets import METHODS

RESULTS = "benchmarks/results/cadence_jaxmarl.json"
ENV_KWARGS = {"N": 3, "local_ratio": 0.5, "max_cycles": 25, "continuous_actions": False}
N_ENVS = 8


def run(method: str, timesteps: int, seed: int) -> dict[str, object]:
    """
    Train at JaxMARL's cadence and evaluate greedily.

    :param method: a name of :data:`~sb3_emix.zoo.presets.METHODS`
    :param timesteps: joint env steps
    :param seed: seed of the model and the envs
    :return: the settings and figures
    """
    overlap = (os.cpu_count() or 1) >= 2
    model = EMIX(
        "MlpPolicy",
        simple_spread(**ENV_KWARGS),
        n_envs=N_ENVS,
        train_freq=(N_ENVS, "episode"),
        gradient_steps=1,
        gamma=0.9,
        overlap_learning=overlap,
        seed=seed,
        device="cpu",
        **METHODS[method],
    )
    load_before = os.getloadavg()
    start = time.perf_counter()
    model.learn(timesteps)
    seconds = time.perf_counter() - start
    eval_env = make_team_vec_env(simple_spread(**ENV_KWARGS))
    eval_env.seed(seed + 1000)
    mean, std = evaluate_policy(model, eval_env, n_eval_episodes=20, deterministic=True)
    return {
        "method": method,
        "timesteps": model.num_timesteps,
        "n_envs": N_ENVS,
        "train_freq": [N_ENVS, "episode"],
        "gamma": 0.9,
        "overlap_learning": overlap,
        "gradient_steps_taken": model.n_updates,
        "learn_seconds": seconds,
        "steps_per_s": model.num_timesteps / seconds,
        "greedy_return_mean": float(mean),
        "greedy_return_std": float(std),
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
    }


def main() -> None:
    """Run, print and write the row."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--method", choices=list(METHODS), default="EMIX", help="(default EMIX: its defaults)")
    parser.add_argument("--timesteps", type=int, default=500_000, help="joint env steps (default 500000)")
    parser.add_argument("--seed", type=int, default=0, help="(default 0)")
    parser.add_argument("--out", help=f"JSON file (default {RESULTS}, where the row is added; a run under 500k: none)")
    args = parser.parse_args()
    th.set_num_threads(1)
    row = run(args.method, args.timesteps, args.seed)
    print(json.dumps(row))
    if args.out is None and args.timesteps < 500_000:
        return
    out = Path(args.out or RESULTS)
    rows = json.loads(out.read_text()) if out.is_file() else []
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps([*rows, row], indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
