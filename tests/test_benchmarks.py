"""The benchmark scripts' command lines (their measurements are stubbed: seconds, not minutes)."""

from __future__ import annotations

import functools
import importlib.util
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

from sb3_emix.buffers import EpisodeAccumulator

REPO = Path(__file__).resolve().parents[1]


def load_script(name: str = "throughput"):
    """benchmarks/<name>.py as a module (it is a script, not part of the package)."""
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def throughput(monkeypatch):
    """benchmarks/throughput.py as a module, with every measurement replaced by a constant."""
    module = load_script()
    for name in ["env_only", "acting_only", "training"]:
        monkeypatch.setattr(module, name, lambda *args, **kwargs: 1000.0)
    monkeypatch.setattr(module, "learner_times", lambda task, methods, repeats: {m: [1.0] * repeats for m in methods})
    monkeypatch.setattr(module, "learner_start_s", lambda *args, **kwargs: 1.0)
    ms = {**dict.fromkeys(module.PARTS, 1.0), "other": 1.0}
    breakdown = {"settings": {}, "episodes": 1, "gradient_steps": 1, "steps_per_s": 1.0, "wall_ms": 9.0, "ms": ms}
    monkeypatch.setattr(module, "breakdown", lambda *args, **kwargs: breakdown)
    memory = {"peak_rss_mb": 1.0, "buffer_mb": 1.0, "episodes": 1, "buffer_capacity": 5000, "updates": 0}
    monkeypatch.setattr(module, "memory", lambda *args, **kwargs: memory)
    return module


def test_throughput_quick_leaves_the_committed_results_alone(throughput, tmp_path, monkeypatch):
    # The default output path is relative to the working directory, as when run from the repo.
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["throughput.py", "--quick", "--repeats", "1"])
    throughput.main()
    assert not (tmp_path / "benchmarks" / "results" / "throughput.json").exists()
    assert list(tmp_path.rglob("*.json")) == []


def test_throughput_writes_the_results_where_asked(throughput, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["throughput.py", "--quick", "--repeats", "1", "--out", "quick.json"])
    throughput.main()
    assert set(json.loads((tmp_path / "quick.json").read_text())["tasks"]) == set(throughput.TASKS)
    monkeypatch.setattr(sys, "argv", ["throughput.py", "--repeats", "1"])
    throughput.main()
    assert (tmp_path / "benchmarks" / "results" / "throughput.json").is_file()


def test_throughput_smax_writes_a_row_per_copy_count_with_both_cadences(throughput, tmp_path, monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(throughput, "training", lambda task, steps, **kw: calls.append(kw) or 1000.0)
    monkeypatch.setattr(throughput, "smax_compile_s", lambda n_envs: 10.0 + n_envs)
    monkeypatch.setattr(sys, "argv", ["throughput.py", "--smax", "--quick", "--repeats", "1", "--out", "s.json"])
    monkeypatch.chdir(tmp_path)
    throughput.main()
    smax = json.loads((tmp_path / "s.json").read_text())["smax"]
    assert [row["n_envs"] for row in smax["rows"]] == list(throughput.SMAX_N_ENVS)
    assert smax["compile_s"] == {"1": 11.0, "16": 26.0}
    cadences = {(kw["n_envs"], kw["overlap_learning"], kw["train_freq"], kw["gradient_steps"]) for kw in calls}
    assert (16, True, (128, "step"), 8) in cadences and (16, False, (1, "episode"), 1) in cadences
    assert "| 16 | 1,000 |" in capsys.readouterr().out


def test_breakdown_parts_are_non_negative_and_add_up_to_at_most_the_wall_time():
    throughput = load_script()
    originals = [th.Tensor.backward, EpisodeAccumulator.add, th.nn.utils.clip_grad_norm_]
    # Tiny: 2-episode batches, 2 timed episodes of simple_spread (25 steps each), QMIX's settings.
    result = throughput.breakdown("simple_spread", throughput.METHODS["QMIX"], episodes=2, repeats=1, batch_size=2)
    ms = result["ms"]
    assert set(ms) == {*throughput.PARTS, "other"}
    assert result["episodes"] == 2 and result["gradient_steps"] == 2  # the paper's cadence: one per episode
    # Every shim caught its calls: a renamed method would read as 0 ms and move its time into "other".
    assert all(ms[part] > 0 for part in throughput.PARTS)
    assert sum(ms[part] for part in throughput.PARTS) <= result["wall_ms"]
    assert ms["other"] >= 0
    # The shims are gone after the measurement: the package is as it was.
    assert [th.Tensor.backward, EpisodeAccumulator.add, th.nn.utils.clip_grad_norm_] == originals


def test_part_timer_takes_nested_calls_off_their_caller_and_restores_what_it_wrapped():
    throughput = load_script()

    class Work:
        def inner(self):
            return sum(range(1000))

        def outer(self):
            return self.inner() + 1

    work, timer = Work(), throughput.PartTimer()
    timer.wrap(work, "inner", "env")
    timer.wrap(Work, "outer", "acting")
    start = throughput.time.perf_counter()
    assert work.outer() == sum(range(1000)) + 1
    wall = throughput.time.perf_counter() - start
    assert timer.calls["env"] == timer.calls["acting"] == 1
    assert 0 < timer.seconds["env"] and 0 <= timer.seconds["acting"]
    assert timer.seconds["env"] + timer.seconds["acting"] <= wall
    timer.restore()
    assert "inner" not in vars(work) and Work.outer.__name__ == "outer" and not hasattr(Work.outer, "__wrapped__")


def learning_row(task: str, method: str, seed: int, step: int, ret: float, win: float, wall: float) -> dict:
    """One evaluation row of a learning run, as learning.csv holds it (no train/ metrics)."""
    row = dict(task=task, method=method, seed=seed, timesteps=step, eval_return_mean=ret, eval_return_std=1.0)
    nan = float("nan")
    metrics = dict.fromkeys(("energy_ratio", "surprise_to_reward", "head_gap", "oldest_head_min", "replay_ratio"), nan)
    return {**row, "eval_win_rate": win, **metrics, "wall_time_s": wall}


def test_the_learning_report_pairs_runs_by_seed():
    sys.path.insert(0, str(REPO / "benchmarks"))
    import learning_report

    rows = []
    for seed, (base, other) in enumerate([(1.0, 2.0), (2.0, 4.0), (3.0, 6.0), (4.0, 8.0), (5.0, 10.0)]):
        for method, final in (("TwinQMIX", base), ("EMIX-scaled", other)):
            for step, value in ((0, 0.0), (10, final - 1), (20, final - 1), (30, final)):
                rows.append(dict(task="t", method=method, seed=seed, timesteps=step, eval_return_mean=value))
    seeds, final, last3 = learning_report.paired_differences(rows, "t", "EMIX-scaled", "TwinQMIX")
    assert seeds == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(final, [1, 2, 3, 4, 5])
    np.testing.assert_allclose(last3, final)  # each run's last three are final - 1, final - 1, final
    # Five positive differences: the exact two-sided signed-rank p-value is 2 / 2**5.
    assert learning_report.wilcoxon_p(final) == pytest.approx(0.0625)
    table = learning_report.paired_table(rows, ["t"], ["TwinQMIX", "EMIX-scaled"], "TwinQMIX")
    # mean 3, sd sqrt(2.5), t(0.975, 4) = 2.776: half-width 1.963
    assert "| t | 0.000 | 3.000 | EMIX-scaled | 5 | +3.000 [+1.037, +4.963] | 0.0625 |" in table


def test_the_learning_report_writes_its_rows_as_marl_eval_json_with_one_mean_per_evaluation(tmp_path, capsys):
    sys.path.insert(0, str(REPO / "benchmarks"))
    import learning_report

    rows = []
    for method, seed in (("QMIX", 0), ("EMIX", 2)):
        # Out of order: the export sorts a run's evaluations by step.
        for step, ret, win, wall in (
            (50_000, 7.5 + seed, 0.25, 30.0),
            (0, 1.5, 0.0, 2.0),
            (100_000, 15.0 - seed, 0.5, 61.0),
        ):
            rows.append(learning_row("smax-3m", method, seed, step, ret, win, wall))
    rows.append({**rows[0], "task": "climbing", "eval_win_rate": float("nan")})
    bench = tmp_path / "bench"
    bench.mkdir()
    learning_report.write_combined_csv(rows, bench / "learning.csv")
    out = tmp_path / "marl_eval.json"
    assert learning_report.main([str(bench), "--marl-eval", str(out)]) == 0
    assert "holds one value, that mean" in capsys.readouterr().out
    data = json.loads(out.read_text())
    assert sorted(data) == ["matrix_games", "smax"]
    emix = data["smax"]["smax-3m"]["EMIX"]["seed_2"]
    # Steps in the order of training, from step_0 (the untrained evaluation at 0 steps).
    assert list(emix) == ["step_0", "step_1", "step_2", "absolute_metrics"]
    assert emix["step_0"] == {"step_count": 0, "elapsed_time": 2.0, "return": [1.5], "win_rate": [0.0]}
    assert emix["step_1"] == {"step_count": 50_000, "elapsed_time": 30.0, "return": [9.5], "win_rate": [0.25]}
    assert emix["absolute_metrics"] == {"return": [13.0], "win_rate": [0.5]}  # the last evaluation
    assert data["smax"]["smax-3m"]["QMIX"]["seed_0"]["absolute_metrics"]["return"] == [15.0]
    climbing = data["matrix_games"]["climbing"]["QMIX"]["seed_0"]
    assert climbing["step_0"] == {"step_count": 50_000, "elapsed_time": 30.0, "return": [7.5]}  # no wins: no win_rate


def test_a_grids_committed_rows_split_into_the_complete_runs_that_resume_skips(tmp_path, capsys):
    sys.path.insert(0, str(REPO / "benchmarks"))
    import learning_report
    import learning_runs

    rows = [
        learning_row("smax-3m", method, seed, step, 0.5 + step, step / 200, 2.0 * step)
        for method, seed in (("QMIX", 0), ("EMIX", 3))
        for step in (0, 50, 100)
    ]
    committed = tmp_path / "committed"
    committed.mkdir()
    learning_report.write_combined_csv(rows, committed / "learning.csv")
    grid = tmp_path / "grid"
    assert learning_report.main([str(committed), "--split-runs", str(grid)]) == 0
    assert "2 complete runs" in capsys.readouterr().out
    for method, seed in (("QMIX", 0), ("EMIX", 3)):
        spec = learning_runs.RunSpec("smax-3m", method, seed, 100, 50, 8, str(grid))
        assert learning_runs.is_complete(spec)
        run_rows = [r for r in rows if r["method"] == method]
        np.testing.assert_equal(learning_runs.read_run_csv(spec.csv_path), run_rows)
    # a budget the committed runs do not reach is not complete: resume runs it
    assert not learning_runs.is_complete(learning_runs.RunSpec("smax-3m", "QMIX", 0, 200, 50, 8, str(grid)))
    with pytest.raises(SystemExit):
        learning_report.main([str(committed)])  # nothing asked for
    assert "--split-runs" in capsys.readouterr().err


def test_paired_ratio_is_the_median_of_the_per_round_ratios():
    module = load_script()
    ratio = module.paired_ratio([2.0, 3.0, 8.0], [1.0, 1.0, 2.0])
    assert ratio["median"] == 3.0 and ratio["rounds"] == 3
    assert 2.0 <= ratio["ci95"][0] <= 3.0 <= ratio["ci95"][1] <= 4.0


def test_learner_variants_times_each_variant_in_turns_and_counts_a_runs_gradient_steps():
    module = load_script("learner_variants")
    calls = []
    runs = {name: (lambda name=name: calls.append(name)) for name in ("a", "b")}
    assert set(module.times_in_turns(runs, 3)) == {"a", "b"}
    assert calls == ["a", "b"] * 5  # two warm-up rounds, then three timed ones, one of each per round
    # simple_spread: 100k steps of 25-step episodes, one gradient step per episode; the buffer's
    # room to grow into (zero lengths) must not count.
    model, _ = module.fixed_batch_model("simple_spread", {})
    assert len(model.replay_buffer.lengths) > model.replay_buffer.size()
    assert module.gradient_steps_per_run(model, "simple_spread") == 4000
    model.train_freq, model.gradient_steps = TrainFreq(128, TrainFrequencyUnit.STEP), 8
    model.n_envs = 16
    assert module.gradient_steps_per_run(model, "simple_spread") == 100_000 / (128 * 16) * 8


def test_a_learning_run_killed_after_a_checkpoint_resumes_to_the_same_curve(tmp_path, monkeypatch):
    sys.path.insert(0, str(REPO / "benchmarks"))
    import learning_runs

    small = {"learning_starts": 4, "batch_size": 4, "target_update_interval": 5, "exploration_steps": 600}
    monkeypatch.setattr(learning_runs, "model_kwargs_for", lambda task, method: {**small, "beta": 0.1})

    def spec(out):
        # simple_spread's 25-step episodes: a segment boundary cuts episodes in progress.
        return learning_runs.RunSpec("simple_spread", "EMIX", 3, 1200, 200, 2, str(out), checkpoint_every=400)

    def curve(path):
        return [{k: v for k, v in row.items() if k != "wall_time_s"} for row in learning_runs.read_run_csv(path)]

    whole = learning_runs.run_one(spec(tmp_path / "whole"))
    assert whole["timesteps"] == 1200 and not spec(tmp_path / "whole").checkpoint_dir.exists()

    save = learning_runs._save_checkpoint
    saved = []

    def save_then_die(model, run, rows, wall_time):
        save(model, run, rows, wall_time)
        saved.append(model.num_timesteps)
        if len(saved) == 2:
            raise KeyboardInterrupt  # killed after its second checkpoint

    monkeypatch.setattr(learning_runs, "_save_checkpoint", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        learning_runs.run_one(spec(tmp_path / "killed"))
    assert saved == [400, 800] and not spec(tmp_path / "killed").csv_path.exists()
    monkeypatch.setattr(learning_runs, "_save_checkpoint", save)
    resumed = learning_runs.run_one(spec(tmp_path / "killed"))
    assert resumed["timesteps"] == 1200
    assert curve(spec(tmp_path / "killed").csv_path) == curve(spec(tmp_path / "whole").csv_path)


def test_a_checkpoint_interval_that_splits_an_evaluation_interval_is_refused():
    sys.path.insert(0, str(REPO / "benchmarks"))
    import learning_runs

    with pytest.raises(ValueError, match=r"checkpoint_every \(150\) must be a multiple of eval_every \(100\)"):
        learning_runs.RunSpec("climbing", "EMIX", 0, 600, 100, 3, "out", checkpoint_every=150)


def test_the_smax_rule_judges_paired_win_rates_by_the_plans_intervals(tmp_path, capsys, monkeypatch):
    sys.path.insert(0, str(REPO / "benchmarks"))
    import learning_report

    import sb3_emix.zoo.compare

    smax_rule = load_script("smax_rule")
    # rliable's intervals are not checked here: few resamples keep the test short.
    monkeypatch.setattr(sb3_emix.zoo.compare, "compare", functools.partial(sb3_emix.zoo.compare.compare, reps=200))
    # Final win rates (%) per seed; each run is evaluated at 0, 500k and 1M steps with win rates
    # 0, final / 2 and final, so its area under the curve is final / 2 (trapezoids 0.5 * final / 4
    # and 0.5 * 3 * final / 4).
    qmix = np.array([50.0, 60.0, 70.0, 80.0, 90.0])
    finals = {
        ("smax-3m", "QMIX"): qmix,
        ("smax-3m", "EMIX"): qmix + [10, 12, 8, 11, 9],  # every pair ahead: better
        ("smax-3m", "TwinQMIX"): qmix + [5, -5, 3, -3, 0],  # straddles 0: no difference
        ("smax-3m", "EMIX-beta0.1"): qmix + [5, -5, 3, -3, 0] - [20, 22, 18, 21, 19],  # worse than TwinQMIX
        ("smax-3m", "EMIX-beta0.001"): qmix[:4],  # seed 4 missing: open
        **{("smax-10m_vs_11m", m): np.array([1.0, 2.0, 3.0, 4.0, 0.0]) for m in ("QMIX", "EMIX", "TwinQMIX")},
    }
    rows = [
        learning_row(task, method, seed, step, 1.0, final / 100 * step / 1_000_000, 1.0)
        for (task, method), values in finals.items()
        for seed, final in enumerate(values)
        for step in (0, 500_000, 1_000_000)
    ]
    rows.append(learning_row("smax-3s_vs_5z", "QMIX", 100, 1_000_000, 1.0, 0.0, 1.0))
    learning_report.write_combined_csv(rows, tmp_path / "learning.csv")
    assert smax_rule.main(["--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| QMIX | 50.0 (25.0) | 60.0 (30.0) | 70.0 (35.0) | 80.0 (40.0) | 90.0 (45.0) | 70.0 [" in out
    assert "| EMIX - QMIX | 5 | +10.0 [+8.0, +12.0] |" in out  # t(4) = 2.776, sd 1.58: +-1.96
    assert "| EMIX better than QMIX |" in out
    assert "| TwinQMIX - QMIX | 5 | +0.0 [-5.1, +5.1] |" in out and "no difference detected |" in out  # sd 4.12
    assert "EMIX-beta0.1 worse than TwinQMIX |" in out
    assert "| EMIX-beta0.001 - TwinQMIX | 4 |" in out and "open (cells missing) |" in out
    ablation = out.split("### beta ablation")[1]
    assert "probability of improvement over TwinQMIX" in ablation  # the ablation's baseline
    assert re.search(r"^\| TwinQMIX \| 5 \| .* \| \(baseline\) \|$", ablation, re.MULTILINE)
    assert "the map is unlearned\n" in out and "unlearned: described only (no difference detected)" in out
    # The pre-screen: 3s_vs_5z ran a single evaluation at 1M and won nothing; the rest did not run.
    assert "| smax-3s_vs_5z | 0.0% | 0.0% | no |" in out and "Harder map: open" in out


@pytest.mark.parametrize(
    "finals, chosen, why",
    [
        # 3s_vs_5z saturates on one seed; the next two in the paper's gap order qualify (20 and 90 inclusive).
        ({"smax-3s_vs_5z": [99.2, 88.3], "smax-10m_vs_11m": [50.0, 20.0], "smax-5m_vs_6m": [90.0, 60.0]},
         ["smax-10m_vs_11m", "smax-5m_vs_6m"], "two maps qualify"),
        # a map that could outrank the choice has not run: open, though two qualify
        ({"smax-3s_vs_5z": [99.2], "smax-10m_vs_11m": [50.0, 30.0], "smax-5m_vs_6m": [40.0, 60.0]}, [], "open"),
        # the second choice among maps without a recorded gap: the lower mean QMIX rate, once all have run
        ({"smax-3s_vs_5z": [0.0, 0.0], "smax-10m_vs_11m": [19.9, 30.0], "smax-5m_vs_6m": [50.0, 50.0],
          "smax-3m": [95.0, 96.0], "smax-8m": [80.0, 85.0], "smax-2s3z": [30.0, 40.0]}, [], "open: smax-3s5z"),
        ({"smax-3s_vs_5z": [0.0, 0.0], "smax-10m_vs_11m": [19.9, 30.0], "smax-5m_vs_6m": [50.0, 50.0],
          "smax-3m": [95.0, 96.0], "smax-8m": [80.0, 85.0], "smax-2s3z": [30.0, 40.0], "smax-3s5z": [91.0, 50.0]},
         ["smax-5m_vs_6m", "smax-2s3z"], "two maps qualify"),
        # one qualifies: the fallback has both seeds >= 10% (8m's mean 52% is closer) and the mean closest to 55%
        ({"smax-3s_vs_5z": [0.0, 0.0], "smax-10m_vs_11m": [12.0, 30.0], "smax-5m_vs_6m": [50.0, 50.0],
          "smax-3m": [95.0, 96.0], "smax-8m": [99.0, 5.0], "smax-2s3z": [92.0, 95.0], "smax-3s5z": [0.0, 0.0]},
         ["smax-5m_vs_6m", "smax-10m_vs_11m"], "one map qualifies; smax-10m_vs_11m"),
        ({m: [0.0, 0.0] for m in ("smax-3s_vs_5z", "smax-10m_vs_11m", "smax-5m_vs_6m", "smax-3m", "smax-8m",
                                  "smax-2s3z", "smax-3s5z")}, [], "no map qualifies"),
    ],
)  # fmt: skip
def test_the_second_smax_plan_chooses_two_qualifying_maps_in_the_papers_gap_order(finals, chosen, why):
    sys.path.insert(0, str(REPO / "benchmarks"))
    smax_rule = load_script("smax_rule")
    got, said = smax_rule.choose_maps(finals)
    assert got == chosen and said.startswith(why), said


def test_the_second_smax_plans_power_is_its_formula_with_the_binomial_floor():
    smax_rule = load_script("smax_rule")
    # The plan's coefficients: 2.35 s at 5 seeds, 1.41 s at 10.
    assert smax_rule.detectable_difference(1.0, 5) == pytest.approx(2.35, abs=0.005)
    assert smax_rule.detectable_difference(1.0, 10) == pytest.approx(1.41, abs=0.005)
    assert smax_rule.spread([50.0, 30.0]) == pytest.approx(np.std([50.0, 30.0], ddof=1))
    # Two equal seeds at 40%: the binomial floor sqrt(0.4 * 0.6 / 128), in points.
    assert smax_rule.spread([40.0, 40.0]) == pytest.approx(100 * (0.24 / 128) ** 0.5)


def test_the_second_smax_plans_beta_ablation_goes_where_the_methods_learn_most_and_none_below_20():
    smax_rule = load_script("smax_rule")
    high_but_one_unlearned = {"QMIX": [90.0, 90.0], "TwinQMIX": [95.0, 95.0], "EMIX": [10.0, 19.0]}
    learned = {"QMIX": [40.0, 50.0], "TwinQMIX": [45.0, 45.0], "EMIX": [30.0, 30.0]}
    assert smax_rule.ablation_map({"a": high_but_one_unlearned, "b": learned}, 2) == "b"
    assert smax_rule.ablation_map({"a": {**learned, "EMIX": [60.0, 60.0]}, "b": learned}, 2) == "a"
    assert smax_rule.ablation_map({"a": high_but_one_unlearned}, 2) is None
    assert smax_rule.ablation_map({"b": {**learned, "EMIX": [30.0]}}, 2) is None  # a cell missing: open


def test_the_second_smax_study_prints_its_prescreen_power_grid_and_ablation_map(tmp_path, capsys, monkeypatch):
    sys.path.insert(0, str(REPO / "benchmarks"))
    import learning_report

    import sb3_emix.zoo.compare

    smax_rule = load_script("smax_rule")
    monkeypatch.setattr(sb3_emix.zoo.compare, "compare", functools.partial(sb3_emix.zoo.compare.compare, reps=200))
    prescreen = {"smax-3s_vs_5z": (99.2, 88.3), "smax-10m_vs_11m": (50.0, 30.0), "smax-5m_vs_6m": (40.0, 60.0)}
    # 10m_vs_11m's seed 301 resumed at 1M: its code evaluates again there and ends just past 2M.
    resumed = (0, 1_000_000, 1_000_002, 2_000_002)
    rows = [
        learning_row(task, "QMIX", seed, step, 1.0, final / 100 * min(step, 2_000_000) / 2_000_000, 2.0 * seed - 500)
        for task, values in prescreen.items()
        for seed, final in zip((300, 301), values, strict=True)
        for step in (resumed if (task, seed) == ("smax-10m_vs_11m", 301) else (0, 1_000_000, 2_000_000))
    ]
    (tmp_path / "prescreen").mkdir()
    learning_report.write_combined_csv(rows, tmp_path / "prescreen" / "learning.csv")
    qmix = np.array([30.0, 40.0, 50.0, 60.0, 70.0])
    grid = {"QMIX": qmix, "TwinQMIX": qmix + [1, -1, 2, -2, 0], "EMIX": qmix + [10, 12, 8, 11, 9]}
    rows = [
        learning_row(task, method, seed, step, 1.0, final / 100 * step / 2_000_000, 1.0)
        for task in ("smax-10m_vs_11m", "smax-5m_vs_6m")
        for method, values in grid.items()
        for seed, final in enumerate(values + (task == "smax-5m_vs_6m") * 5)  # 5m_vs_6m learned more
        for step in (0, 1_000_000, 2_000_000)
    ]
    learning_report.write_combined_csv(rows, tmp_path / "learning.csv")
    assert smax_rule.main(["--study", "smax2", "--out", str(tmp_path), "--figures", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| smax-3s_vs_5z | +9.47 | 99.2% | 88.3% | no | 101 s |" in out  # the mean of 100 and 102 s
    assert "| smax-10m_vs_11m | +4.99 | 50.0% | 30.0% | yes | 101 s |" in out  # seed 301's last row past 2M
    assert "| smax-3m | +1.47 |  |  | (not complete) |  |" in out
    assert "Chosen maps: smax-10m_vs_11m, smax-5m_vs_6m (two maps qualify)" in out
    # s = sd(50, 30) = 14.1, 2.35 s = 33.2 > 4.99; 40 and 60 the same.
    assert "| smax-10m_vs_11m | 14.1 | 33.2 | 19.9 | +4.99 | no |" in out
    assert out.count("| EMIX - QMIX | 5 | +10.0 [+8.0, +12.0] |") == 2 and "EMIX better than QMIX" in out
    assert "Beta ablation map: smax-5m_vs_6m" in out and "### beta ablation on smax-5m_vs_6m" in out
    assert sorted(p.name for p in tmp_path.glob("*.png")) == ["paired_smax-10m_vs_11m.png", "paired_smax-5m_vs_6m.png"]


@pytest.mark.parametrize("default_offset, reading", [(-20.0, "becomes `frozen`"), (-3.0, "stays `scaled`")])
def test_the_ablation_rule_finds_a_helpful_beta_and_a_default_worse_beyond_delta(
    tmp_path, capsys, default_offset, reading
):
    sys.path.insert(0, str(REPO / "benchmarks"))
    import learning_report

    ablation_rule = load_script("ablation_rule")

    # TwinQMIX gains 200 over the untrained -300, so delta is 10. Differences from TwinQMIX per seed:
    twin = -104.5 + np.arange(10)  # mean -100
    wobble = np.array([1.0, -1.0] * 5)
    offsets = {
        "TwinQMIX": 0.0,
        "EMIX-beta0.001": 3 * wobble,  # straddles 0: not helpful
        # the default: worse beyond delta only where its mean is below -delta too, not just its interval below 0
        "EMIX-beta0.01": default_offset + wobble,
        "EMIX-beta0.1": 5 + wobble,  # above 0 with its interval: helpful
        "QMIX": 2 + wobble,  # the reference: described, never judged
    }
    rows = [
        learning_row("simple_spread", method, seed, step, ret, float("nan"), 1.0)
        for method, offset in offsets.items()
        for seed, final in enumerate(twin + offset)
        for step, ret in ((0, -300.0), (80_000, final), (90_000, final), (100_000, final))
    ]
    learning_report.write_combined_csv(rows, tmp_path / "learning.csv")
    assert ablation_rule.main(["--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "delta = 5% of TwinQMIX's gain over the untrained policy = 10.00" in out
    assert "| EMIX-beta0.1 | 10 | +5.00 [+4.25, +5.75] |" in out  # t(9) = 2.262, sd 1.054: +-0.754
    low, high = default_offset - 0.75, default_offset + 0.75
    assert f"| EMIX-beta0.01 | 10 | {default_offset:+.2f} [{low:+.2f}, {high:+.2f}] |" in out
    assert ("worse beyond delta |" in out) == (default_offset < -10)
    assert "| QMIX | 10 | +2.00 [+1.25, +2.75] |" in out and "described only |" in out
    assert "Helpful at: EMIX-beta0.1." in out and f"The default reading {reading}" in out


@pytest.mark.parametrize("climbing_offset, verdict", [(1.0, "becomes"), (-2.0, "does not become")])
def test_the_surprise_rule_makes_scaled_the_default_only_where_every_task_clears_minus_delta(
    tmp_path, capsys, climbing_offset, verdict
):
    sys.path.insert(0, str(REPO / "benchmarks"))
    import learning_report

    surprise_rule = load_script("surprise_rule")
    wobble = np.array([0.5, -0.5] * 5)  # sd 0.527, t(9) = 2.262: intervals of +-0.377
    # EMIX-scaled - TwinQMIX per task; delta is 5% of the payoff range for the matrix games (climbing
    # 2.05, penalty 5.5) and of TwinQMIX's gain over the untrained -300 on simple_spread (200: 10).
    scaled = {"climbing": climbing_offset, "penalty": 1.0, "simple_spread": -9.0}
    rows = []
    for task in ("climbing", "penalty", "simple_spread"):
        base = -100.0 if task == "simple_spread" else 0.0
        for method, offset in (("TwinQMIX", 0.0), ("EMIX-frozen", 0.0), ("EMIX-scaled", scaled[task])):
            noise = np.zeros(10) if method == "TwinQMIX" else wobble
            for seed, final in enumerate(base + offset + noise):
                rows += [
                    learning_row(task, method, seed, step, ret, float("nan"), 1.0)
                    for step, ret in ((0, -300.0), (100, final))
                ]
    learning_report.write_combined_csv(rows, tmp_path / "learning.csv")
    assert surprise_rule.main(["--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    clears = "yes" if climbing_offset > 0 else "NO"  # -2.0 - 0.377 is below -2.05
    assert f"| climbing | 2.05 | EMIX-scaled | 10 | {climbing_offset:+.3f} [" in out and f"| {clears} |" in out
    assert "| simple_spread | 10 | EMIX-scaled | 10 | -9.000 [-9.377, -8.623] | 0.00195 | yes |" in out
    assert f"`scaled` {verdict} the default" in out
    assert "For comparison, EMIX-frozen: every lower end clears -delta: True; positive means: 0 (2 needed)." in out


def test_the_learning_curve_gets_a_win_rate_panel_where_the_runs_have_win_rates(tmp_path):
    sys.path.insert(0, str(REPO / "benchmarks"))
    import learning_report
    from matplotlib.image import imread

    rows = [
        learning_row(task, "QMIX", seed, step, 1.0 + step, win if task == "smax-3m" else float("nan"), 1.0)
        for task, win in (("smax-3m", 0.5), ("climbing", 0.0))
        for seed in (0, 1)
        for step in (0, 50)
    ]
    learning_report.plot_results(rows, tmp_path, ["smax-3m", "climbing"], ["QMIX"])
    # One panel is 7 inches at 100 dpi; the win rate adds a second beside the return.
    assert imread(tmp_path / "learning_smax-3m.png").shape[1] == 1400
    assert imread(tmp_path / "learning_climbing.png").shape[1] == 700


def test_the_learner_rate_times_every_part_of_a_step_and_removes_its_shims():
    learner_rate = load_script("learner_rate")
    from sb3_emix.agents import PackedGRU, RNNAgent

    originals = [RNNAgent.q_values, PackedGRU.forward, PackedGRU.backward, th.Tensor.backward]
    models = learner_rate.models_on_one_buffer("simple_spread", 200, ("QMIX", "EMIX"))
    assert models["QMIX"].replay_buffer is models["EMIX"].replay_buffer
    # Episodes of many lengths, so that the packed GRU runs (without padding nn.GRU does).
    from conftest import toy_model
    from toy_env import ToyEnv

    env = ToyEnv(max_steps=12, random_length=True)
    models = {name: toy_model(env, **learner_rate.METHODS[name]) for name in models}
    buffer = models["QMIX"].replay_buffer
    models["QMIX"].learning_starts = 10**9
    with pytest.warns(UserWarning, match="no gradient step"):  # collecting only is the point
        models["QMIX"].learn(300)
    for model in models.values():
        model.replay_buffer = buffer
    assert len(set(buffer.lengths[: buffer.size()].tolist())) > 1
    ms = learner_rate.where_time_goes(models["EMIX"], batch_size=4, rounds=2)
    assert set(ms) == {*learner_rate.PARTS, "sampling", "the rest"}
    # Every shim caught its calls: a renamed function would read as 0 ms and move into "the rest".
    assert all(ms[part] > 0 for part in (*learner_rate.PARTS, "sampling"))
    assert ms["the rest"] >= 0
    assert [RNNAgent.q_values, PackedGRU.forward, PackedGRU.backward, th.Tensor.backward] == originals
    rows = learner_rate.rate_rows(models, [4], rounds=2, baseline=("QMIX",))
    assert rows[0]["QMIX_per_s"] > 0 and rows[0]["QMIX padded_per_s"] > 0 and "QMIX_padded_over_packed" in rows[0]
    assert [RNNAgent.q_values, PackedGRU.forward, PackedGRU.backward, th.Tensor.backward] == originals


def test_jaxmarls_rates_come_from_the_differences_between_its_programs():
    learner_rate = load_script("learner_rate")
    config = {"BUFFER_BATCH_SIZE": 32, "NUM_STEPS": 128, "NUM_ENVS": 16}
    runs = [
        {"timesteps": 81_920, "epochs": 8, "grad_steps": 72, "s": 6.0},
        {"timesteps": 204_800, "epochs": 8, "grad_steps": 552, "s": 30.0},
        {"timesteps": 204_800, "epochs": 16, "grad_steps": 1104, "s": 57.6},
    ]
    rates = learner_rate.jaxmarl_rates({"runs": runs, "config": config, "jax": "x"}, one_core=True)
    assert rates["whole_loop_env_steps_per_s"] == pytest.approx(122_880 / 24.0)
    assert rates["sampled_per_env_step"] == 16.0  # 8 steps of 32 x 128 per 16 x 128 env steps
    assert rates["whole_loop_transitions_per_s"] == pytest.approx(16 * 122_880 / 24.0)
    assert rates["learner_ms"] == pytest.approx(1000 * 27.6 / 552)
    assert rates["learner_transitions_per_s"] == pytest.approx(4096 / (27.6 / 552))
