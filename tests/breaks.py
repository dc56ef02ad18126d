"""Break EMIX's loss on purpose, one way at a time, and check that the tests notice.

    python tests/breaks.py            # every break; exit status 1 if one goes unnoticed
    python tests/breaks.py terminal   # only the breaks whose name contains "terminal"

Each break is a textual change to one file of ``sb3_emix/`` (the loss, the networks, the policy,
the algorithm, the buffer) in a copy of the repository (the working tree is never touched, so
runs in progress are not disturbed). A break is *caught* when one of :data:`TESTS` fails against
the broken copy.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TESTS = [
    "tests/test_reference_loss.py",
    "tests/test_algorithm.py",
    "tests/test_surprise.py",
    "tests/test_invariants.py",
    "tests/test_ownership.py",
    "tests/test_energy_sources.py",
    "tests/test_mixers.py",
    "tests/test_targets.py",
    "tests/test_packing.py",
]
LOSS, POLICIES, EMIX = "sb3_emix/loss.py", "sb3_emix/policies.py", "sb3_emix/emix.py"
AGENTS, SURPRISE, BUFFERS = "sb3_emix/agents.py", "sb3_emix/surprise.py", "sb3_emix/buffers.py"
MIXERS_FILE, PRESETS = "sb3_emix/mixers.py", "sb3_emix/zoo/presets.py"
SMAX_STEPS_LINE = '"gradient_steps": 36'

# (name, file, [(original text, its broken replacement), ...])
BREAKS = [
    ("min -> max over target mixers", LOSS, [(".min(0).values", ".max(0).values")]),
    ("sign of beta*E (frozen)", LOSS, [("return energy, beta * energy", "return energy, -beta * energy")]),
    ("E = lse - lse' (sign of the energy)", LOSS,
     [("energy = (lse_next - lse) * non_terminal", "energy = (lse - lse_next) * non_terminal")]),
    ("gamma dropped", LOSS, [("batch.rewards + settings.gamma * (1.0", "batch.rewards + (1.0")]),
    ("terminated ignored", LOSS, [("(1.0 - batch.terminated) * q_tot_next", "q_tot_next")]),
    ("s_t for s_t+1 in the target mixers", LOSS,
     [("mixer_targets(chosen.next, batch.state[:, 1:])", "mixer_targets(chosen.next, batch.state[:, :t])")]),
    ("q for q_next in the target mixers", LOSS,
     [("mixer_targets(chosen.next,", "mixer_targets(chosen.taken.detach(),")]),
    ("q for q_next in the energies", LOSS,
     [("energy_pair(state, sigma, q, q_next)", "energy_pair(state, sigma, q, q)")]),
    ("a departed agent dropped from E (lse over the alive, as log n'/n)", LOSS,
     [("energy = (lse_next - lse) * non_terminal",
       "alive = batch.alive.sum(-1).clamp(min=1).log()\n"
       "    energy = (lse_next - lse + alive[:, 1:] - alive[:, :-1]) * non_terminal")]),
    ("the scaled statistics of q and sigma over the alive agents only", SURPRISE,
     [("agent_steps = batch.mask.unsqueeze(-1).expand_as(q)",
       "agent_steps = batch.mask.unsqueeze(-1) * batch.alive[:, :t]")]),
    ("padding mask dropped", LOSS, [("td = (q_tot - target) * mask", "td = q_tot - target")]),
    ("next action from step t, not t+1", LOSS, [("a_next = q_all[:, 1:]", "a_next = q_all[:, :t]")]),
    # The scaled reading.
    ("rho_r dropped", SURPRISE, [("return beta * self.reward.rms() * ((energy", "return beta * ((energy")]),
    ("clip removed", SURPRISE, [(".clamp(-self.CLIP, self.CLIP)", "")]),
    ("energy std floor removed", SURPRISE, [(".clamp(min=self.ENERGY_STD_FLOOR)", "")]),
    ("E not centred (scaled)", SURPRISE, [("((energy - self.energy.mean) / sigma_e)", "(energy / sigma_e)")]),
    # What E measures: one network, no term at terminals.
    ("E from two networks (online q at s, target q_next at s')", LOSS,
     [("q, q_next, beta = chosen.target, chosen.next, settings.beta",
       "q, q_next, beta = chosen.taken.detach(), chosen.next, settings.beta")]),
    ("chunks: the target side handed to the loss with target and next swapped",
     LOSS, [("return ChosenQ(q, known.target, known.next)", "return ChosenQ(q, known.next, known.target)")]),
    ("chunks: the term of the handed energy dropped", LOSS,
     [("term = policy.surprise_scale.term(energy, settings.beta)",
       "term = 0 * policy.surprise_scale.term(energy, settings.beta)")]),
    ("E kept at true terminals", LOSS, [("energy = (lse_next - lse) * non_terminal", "energy = lse_next - lse")]),
    ("scaled term kept at true terminals", LOSS,
     [("return energy, scale.term(energy, beta) * non_terminal", "return energy, scale.term(energy, beta)")]),
    ("energy statistics fed terminal steps", SURPRISE,
     [("RunningMoments.moments(e, chunk.mask * (1.0 - chunk.terminated))", "RunningMoments.moments(e, chunk.mask)")]),
    ("statistics restored only on a refused step, not on any exception", LOSS,
     [("    except BaseException:\n        if saved is not None:",
       "    except FloatingPointError:\n        if saved is not None:")]),
    ("inputs not standardised", SURPRISE,
     [("state, sigma = self.state.standardise(state), self.sigma.standardise(sigma)", "pass")]),
    ("running statistics left out of the checkpoint", SURPRISE,
     [('th.zeros(shape))', 'th.zeros(shape), persistent=False)'),
      ('th.ones(shape))', 'th.ones(shape), persistent=False)'),
      ('th.zeros(()))', 'th.zeros(()), persistent=False)')]),
    ("chunks' moments combined without their between-chunk spread", SURPRISE,
     [(" + delta**2 * total * other_total / both**2", "")]),
    ("running statistics never forget (rate ignored)", SURPRISE,
     [("k = th.clamp(1.0 / self.count, min=self.rate)", "k = 1.0 / self.count")]),
    ("surprise mixer handed to the optimizer", POLICIES,
     [("for module in (self.agent, self.mixer) for p", "for module in (self.agent, self.mixer, self.surprise_mixer)"
       " if module is not None for p")]),
    # The surprise mixer's fused first layer.
    ("surprise mixer: sigma weighting the intercept row", SURPRISE,
     [("th.stack([one, sigma, one, q, one], -1)", "th.stack([one, one, sigma, q, one], -1)")]),
    ("surprise mixer: the q rows off by one", SURPRISE,
     [("rows += [q_rows, q_rows + len(q_tables[0])]", "rows += [q_rows + 1, q_rows + 1 + len(q_tables[0])]")]),
    # Outside the loss.
    ("target agent copy in update_targets a no-op", POLICIES,
     [("        self.agent_target.load_state_dict(self.agent.state_dict())\n        for head in mixer_heads:",
       "        for head in mixer_heads:")]),
    ("the first target update fills one head, not every head", LOSS,
     [("range(m) if k == 1 else", "[0] if k == 1 else")]),
    ("targets counted in collected episodes again", EMIX,
     [("self.max_grad_norm, self.target_update_interval)", "self.max_grad_norm, 10**9)"),
      ("from sb3_emix.loss import LossSettings,", "from sb3_emix.loss import update_targets_if_due, LossSettings,"),
      ("self._episode_num += int(dones.sum())",
       "self._episode_num += int(dones.sum())\n"
       "                    for episode in range(self._episode_num - int(dones.sum()) + 1, self._episode_num + 1):\n"
       "                        update_targets_if_due(self.policy, episode, self.target_update_interval)")]),
    ("QMIX's weights not made non-negative", MIXERS_FILE,
     [("w1 = self._mlp(self.hyper_w1, s).abs()", "w1 = self._mlp(self.hyper_w1, s)")]),
    ("the SMAX presets' replay ratio below the anchors'", PRESETS,
     [(SMAX_STEPS_LINE, SMAX_STEPS_LINE.replace("36", "8"))]),
    ("GRU state not reset at an episode end", POLICIES,
     [("return hidden.masked_fill(starts[:, None, None], 0.0), prev_actions", "return hidden, prev_actions")]),
    ("gradient clipping removed", LOSS,
     [("clip_grad_norm_(policy.online_parameters, settings.max_grad_norm)",
       "clip_grad_norm_(policy.online_parameters, float('inf'))")]),
    # Acting in numpy (AgentSnapshot).
    ("numpy acting: reset and update gates swapped", AGENTS,
     [("reset_update[:, :size] * gates_h", "reset_update[:, size:] * gates_h")]),
    ("numpy acting: the previous action's row off by one", AGENTS,
     [("self.action_rows[prev_actions.numpy().reshape(e * n) + 1]",
       "self.action_rows[prev_actions.numpy().reshape(e * n)]")]),
    ("acting: masked actions allowed", POLICIES,
     [("actions = np.where(mask, q.cpu().numpy(), -np.inf).argmax(-1)", "actions = q.cpu().numpy().argmax(-1)")]),
    # Common random numbers.
    ("one shared generator for the weights and exploration", POLICIES,
     [("            with th.random.fork_rng(devices=[]):\n"
       "                th.manual_seed(derived_seed(base_seed, stream))\n"
       "                return make()", "            return make()"),
      ("draw = np.random.random if rng is None else rng.random",
       "draw = lambda shape: th.rand(shape).numpy()")]),
    ("exploration from numpy's global generator", EMIX,
     [("self.exploration_rate, agent, self._exploration_rng", "self.exploration_rate, agent, None")]),
    ("replay sampling from numpy's global generator", BUFFERS,
     [("idx = self.rng.integers(0, self.size(), size=batch_size)",
       "idx = np.random.randint(0, self.size(), size=batch_size)")]),
    ("acting weights taken once, not at every rollout", EMIX,
     [("agent = self._acting_agent().for_acting(env.num_envs)",
       "agent = self.__dict__.setdefault('_stale', self._acting_agent().for_acting(env.num_envs))")]),
    ("packed GRU: carried gradient without the update gate", AGENTS,
     [("th.addmm(d * z[rows], g.view(k, 3 * size)", "th.addmm(d, g.view(k, 3 * size)")]),
    ("packed GRU: no gradient carried to earlier steps", AGENTS,
     [("d = th.add(grad_h[:k], grad_out[rows], out=grad_step[rows])", "d = grad_step[rows].copy_(grad_out[rows])")]),
    ("packed GRU: the reset gate on the input's share", AGENTS,
     [("n = th.tanh(th.addcmul(gates_x[:, 2 * size :], r, gates_h[:, 2 * size :]))",
       "n = th.tanh(th.addcmul(gates_h[:, 2 * size :], r, gates_x[:, 2 * size :]))")]),
    ("packed layout: sequences not sorted", AGENTS,
     [("order = th.argsort(lengths, descending=True, stable=True)", "order = th.arange(len(lengths))")]),
    ("end to end: the slot after an episode's last row reads its padding", BUFFERS,
     [("source = th.where(last, source - source % rows + rows - 1, source)", "source = source")]),
    ("end to end: a row dropped at each episode's end", BUFFERS,
     [("index = (steps <= lengths).flatten()", "index = (steps < lengths).flatten()")]),
    ("chunks: episodes counted by padded rows of one step", BUFFERS,
     [("rows = ((self.mask.sum(1) + 1) * self.obs.shape[2]).tolist()", "rows = [1] * len(self.mask)")]),
]  # fmt: skip


def main(only: str = "") -> int:
    """
    Apply every break in a scratch copy and run the tests against it.

    :param only: apply only the breaks whose name contains this text (default: all)
    :return: 0 when every break was caught, 1 otherwise
    """
    breaks = [b for b in BREAKS if only in b[0]]
    missed = []
    with tempfile.TemporaryDirectory() as scratch:
        copy = Path(scratch) / "repo"
        shutil.copytree(ROOT, copy, ignore=shutil.ignore_patterns(".git", ".venv", ".ci-venv*", "benchmarks", "runs"))
        env = {**os.environ, "PYTHONPATH": str(copy), "OMP_NUM_THREADS": "1"}
        for name, path, edits in breaks:
            source = (ROOT / path).read_text()
            broken = source
            absent = [original for original, _ in edits if original not in source]
            if absent:
                print(f"NOT APPLIED  {name}: {absent[0]!r} is not in {path}")
                missed.append(name)
                continue
            for original, replacement in edits:
                broken = broken.replace(original, replacement)
            (copy / path).write_text(broken)
            result = subprocess.run(
                [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *TESTS],
                cwd=copy,
                env=env,
                capture_output=True,
                text=True,
            )
            (copy / path).write_text(source)
            caught = result.returncode != 0
            summary = result.stdout.strip().splitlines()[-1] if result.stdout.strip() else result.stderr[-200:]
            failed = [line.split()[1] for line in result.stdout.splitlines() if line.startswith("FAILED ")]
            if failed:
                summary += f" ({failed[0].split(' - ')[0]})"
            print(f"{'caught' if caught else 'MISSED':<12} {name}: {summary}", flush=True)
            if not caught:
                missed.append(name)
    print(f"{len(breaks) - len(missed)} of {len(breaks)} breaks caught")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main(" ".join(sys.argv[1:])))
