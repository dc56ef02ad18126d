"""Fingerprint what a commit computes: train each benchmark method briefly and hash its parameters.

    python benchmarks/fingerprint.py                     # this checkout
    git worktree add /tmp/old <commit>
    python benchmarks/fingerprint.py --root /tmp/old     # an older commit, to compare

Two commits that print the same hashes train the same networks, bit for bit, for these methods
on this machine: a code change between them did not change what a benchmark run computes.
``docs/results.md`` uses it to show that the learning runs, which each started from the working
tree of their moment, all computed what the commit at the start of the benchmark computes.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import warnings
from pathlib import Path


def main() -> None:
    """Print ``method n_updates hash`` for each method."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default=str(Path(__file__).resolve().parent.parent), help="repository to import")
    parser.add_argument("--task", default="simple_spread", help="preset name")
    parser.add_argument("--timesteps", type=int, default=2000, help="joint env steps per method")
    parser.add_argument(
        "--methods",
        nargs="+",
        default=["QMIX", "TwinQMIX", "EMIX-frozen", "EMIX-scaled"],
    )
    args = parser.parse_args()
    sys.path[:0] = [args.root, str(Path(args.root) / "benchmarks")]
    import torch as th
    from learning import BENCH_METHODS  # the benchmark's own method table

    import sb3_emix
    from sb3_emix import EMIX

    try:
        from sb3_emix.zoo.presets import get_preset, make_env
    except ImportError:  # a tree from before the library and the zoo were apart
        from sb3_emix.presets import get_preset, make_env

    if not sb3_emix.__file__.startswith(str(Path(args.root).resolve())):
        raise SystemExit(f"imported {sb3_emix.__file__}, not the package under {args.root}")
    th.set_num_threads(1)
    warnings.simplefilter("ignore")
    for method in args.methods:
        kwargs = {**get_preset(args.task)["model_kwargs"], **BENCH_METHODS[method]}
        # Frequent target updates, so a short run goes through several of them.
        model = EMIX("MlpPolicy", make_env(args.task), seed=0, device="cpu", target_update_interval=20, **kwargs)
        model.learn(args.timesteps, log_interval=None)
        digest = hashlib.sha256()
        for _name, value in sorted(model.policy.state_dict().items()):
            digest.update(value.detach().cpu().numpy().tobytes())
        # A tree from before the public counter has only SB3's private one.
        n_updates = model.n_updates if hasattr(type(model), "n_updates") else model._n_updates
        print(f"{method} {n_updates} {digest.hexdigest()[:16]}", flush=True)


if __name__ == "__main__":
    main()
