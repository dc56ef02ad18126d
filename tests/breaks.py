"""Break EMIX's loss on purpose, one way at a time, and check that the tests notice.

    python tests/breaks.py            # every break; exit status 1 if one goes unnoticed

Each break is a textual change to ``sb3_emix/emix.py`` in a copy of the repository (the
working tree is never touched, so runs in progress are not disturbed). A break is *caught* when
``tests/test_reference_loss.py`` or ``tests/test_algorithm.py`` fails against the broken copy.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TESTS = ["tests/test_reference_loss.py", "tests/test_algorithm.py"]
# (name, the original text in sb3_emix/emix.py, its broken replacement)
BREAKS = [
    ("min -> max over target mixers", ".min(0).values", ".max(0).values"),
    ("sign of beta*lse' (detached)", "target = target + beta * lse_next", "target = target - beta * lse_next"),
    ("sign of beta*lse' (frozen)", "beta * (lse_next - lse)", "beta * (-lse_next - lse)"),
    ("beta*lse dropped from pred", "pred = pred + beta * lse", "pred = pred"),
    ("gamma dropped", "batch.rewards + self.gamma * (1.0", "batch.rewards + (1.0"),
    ("terminated ignored", "(1.0 - batch.terminated) * q_tot_next", "q_tot_next"),
    ("s_t for s_t+1 in the target mixers",
     "mixer_targets(q_next, batch.state[:, 1:])", "mixer_targets(q_next, batch.state[:, :t])"),
    ("q for q_next in the target mixers", "mixer_targets(q_next,", "mixer_targets(q.detach(),"),
    ("q for q_next in the surprise target",
     "[:, 1:], q_next, sigma[:, 1:], alive[:, 1:])\n", "[:, 1:], q.detach(), sigma[:, 1:], alive[:, 1:])\n"),
    ("padding mask dropped", "td = (pred - target) * mask", "td = pred - target"),
    ("detach of q removed", "energy_pair(batch.state, sigma, alive, q.detach(), q_next)",
     "energy_pair(batch.state, sigma, alive, q, q_next)"),
    ("online surprise mixer for the target one",
     "lse_next = policy.surprise_mixer_target(", "lse_next = policy.surprise_mixer("),
    ("frozen energies with their gradient (no_grad removed)",
     "with th.no_grad():\n                    lse, lse_next", "if True:\n                    lse, lse_next"),
    ("q' for q in the frozen energies", "energy_pair(batch.state, sigma, alive, q, q_next)",
     "energy_pair(batch.state, sigma, alive, q_next, q_next)"),
    ("next action from step t, not t+1", "a_next = q_all[:, 1:]", "a_next = q_all[:, :t]"),
]  # fmt: skip


def main() -> int:
    """
    Apply every break in a scratch copy and run the tests against it.

    :return: 0 when every break was caught, 1 otherwise
    """
    source = (ROOT / "sb3_emix" / "emix.py").read_text()
    missed = []
    with tempfile.TemporaryDirectory() as scratch:
        copy = Path(scratch) / "repo"
        shutil.copytree(ROOT, copy, ignore=shutil.ignore_patterns(".git", ".venv", ".ci-venv*", "benchmarks", "runs"))
        env = {**os.environ, "PYTHONPATH": str(copy), "OMP_NUM_THREADS": "1"}
        for name, original, broken in BREAKS:
            count = source.count(original)
            if count == 0:
                print(f"NOT APPLIED  {name}: {original!r} is not in emix.py")
                missed.append(name)
                continue
            (copy / "sb3_emix" / "emix.py").write_text(source.replace(original, broken))
            result = subprocess.run(
                [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *TESTS],
                cwd=copy,
                env=env,
                capture_output=True,
                text=True,
            )
            caught = result.returncode != 0
            summary = result.stdout.strip().splitlines()[-1] if result.stdout.strip() else result.stderr[-200:]
            print(f"{'caught' if caught else 'MISSED':<12} {name} ({count}x): {summary}", flush=True)
            if not caught:
                missed.append(name)
        (copy / "sb3_emix" / "emix.py").write_text(source)
    print(f"{len(BREAKS) - len(missed)} of {len(BREAKS)} breaks caught")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
