"""Watching a policy (``sb3-emix record``, the main job's GIF) and comparing runs with rliable."""

from __future__ import annotations

import json

import imageio.v3 as iio
import numpy as np
import pytest
from conftest import spread_env
from toy_env import ToyEnv

from sb3_emix import EMIX, make_team_vec_env
from sb3_emix.zoo.cli import main
from sb3_emix.zoo.compare import compare, comparison_table, scores_from_run_folders
from sb3_emix.zoo.marl_eval import environment_name
from sb3_emix.zoo.record import RecordError, _captioned, record


def spread_model(tmp_path):
    model = EMIX("MlpPolicy", spread_env(max_cycles=6), seed=0, device="cpu")
    model.save(tmp_path / "model.zip")
    return model


def test_a_recording_has_one_readable_frame_per_step_and_the_return_in_its_name(tmp_path):
    model = spread_model(tmp_path)
    recordings = record(model, spread_env(max_cycles=6, render_mode="rgb_array"), tmp_path / "out" / "m", n_episodes=2)
    assert len(recordings) == 2
    for i, recording in enumerate(recordings):
        gif = recording.paths[0]
        assert gif.name == f"m_episode{i}_return{recording.team_return:.2f}.gif" and gif.is_file()
        frames = iio.imread(gif)
        assert frames.shape[0] == recording.n_frames == 6 and frames.shape[-1] == 3
    assert recordings[0].team_return != recordings[1].team_return  # two different episodes


def test_an_env_without_rgb_array_gets_a_one_line_message(tmp_path):
    model = EMIX("MlpPolicy", ToyEnv(), seed=0, device="cpu")
    with pytest.raises(RecordError, match="render_mode=None.*'rgb_array'"):
        record(model, ToyEnv(), tmp_path / "m")
    model.save(tmp_path / "toy.zip")
    assert main(["record", str(tmp_path / "toy.zip"), "--preset", "climbing", "--output", str(tmp_path)]) == 2
    assert not list(tmp_path.glob("*.gif"))


def test_the_last_frame_shows_the_return_in_the_file_name(tmp_path):
    model = spread_model(tmp_path)
    recording = record(model, spread_env(max_cycles=6, render_mode="rgb_array"), tmp_path / "m")[0]
    last = iio.imread(recording.paths[0])[-1]
    # The caption strip depends only on the text and the width, and survives the GIF unchanged.
    blank = np.zeros((1, last.shape[1], 3), dtype=np.uint8)
    shown = recording.paths[0].name.removeprefix("m_episode0_return").removesuffix(".gif")
    assert shown == f"{recording.team_return:.2f}"
    caption = _captioned(blank, f"episode 0  step 5  return {shown}")[:18]
    assert np.array_equal(last[:18, :, :3], caption)


def record_argv(model: str, output) -> list[str]:
    env_kwargs = '{"N": 3, "local_ratio": 0.0, "max_cycles": 4, "continuous_actions": false}'
    argv = ["record", model, "--env", "sb3_emix.envs:simple_spread", "--env-kwargs", env_kwargs]
    return [*argv, "--episodes", "2", "--output", str(output)]


def test_record_command_writes_the_episodes(tmp_path, capsys):
    (tmp_path / "emix_seed0").mkdir()
    spread_model(tmp_path / "emix_seed0")
    assert main(record_argv(str(tmp_path / "emix_seed0" / "model.zip"), tmp_path / "v")) == 0
    gifs = sorted((tmp_path / "v").glob("emix_seed0_episode*_return*.gif"))
    assert len(gifs) == 2 and all(iio.imread(g).shape[0] == 4 for g in gifs)
    assert "over 4 steps" in capsys.readouterr().out


def test_recordings_of_two_runs_into_one_folder_keep_apart(tmp_path):
    # The same weights in two run folders play the same episodes: only the names can tell them apart.
    for run in ("qmix_seed0", "emix_seed0"):
        (tmp_path / run).mkdir()
        spread_model(tmp_path / run)
    (tmp_path / "emix_seed0" / "model.zip").rename(tmp_path / "emix_seed0" / "best.zip")
    assert main(record_argv(str(tmp_path / "qmix_seed0" / "model.zip"), tmp_path / "v")) == 0
    assert main(record_argv(str(tmp_path / "emix_seed0" / "best"), tmp_path / "v")) == 0
    names = sorted(g.name.partition("_episode")[0] for g in (tmp_path / "v").glob("*.gif"))
    assert names == ["emix_seed0_best"] * 2 + ["qmix_seed0"] * 2


def test_sb3_vec_video_recorder_films_a_team_vec_env(tmp_path):
    # SB3's VecVideoRecorder encodes with MoviePy, which neither SB3 nor sb3_emix installs.
    moviepy = pytest.importorskip("moviepy", reason="SB3's VecVideoRecorder needs MoviePy (pip install moviepy)")
    from stable_baselines3.common.vec_env import VecVideoRecorder

    env = make_team_vec_env(spread_env(max_cycles=4, render_mode="rgb_array"), n_envs=2)
    model = EMIX("MlpPolicy", env, seed=0, device="cpu")
    recorder = VecVideoRecorder(env, str(tmp_path), lambda step: step == 0, video_length=5, name_prefix="spread")
    obs, state, starts = recorder.reset(), None, np.ones(2, dtype=bool)
    for _ in range(5):
        actions, state = model.predict(obs, state, episode_start=starts, deterministic=True)
        obs, _, starts, _ = recorder.step(actions)
    recorder.close()
    clip = moviepy.VideoFileClip(str(tmp_path / "spread-step-0-to-step-5.mp4"))
    # The two copies' frames one above the other (SB3's tile_images), over the steps recorded
    # (six frames given: the reset's and five steps'; MoviePy 2.2 writes one fewer).
    assert tuple(clip.size) == (700, 1400) and clip.n_frames >= 5
    clip.close()


@pytest.mark.parametrize("no_gif", [False, True])
def test_the_main_job_writes_a_gif_of_the_trained_policy_unless_told_not_to(tmp_path, no_gif):
    env_kwargs = '{"N": 3, "local_ratio": 0.0, "max_cycles": 5, "continuous_actions": false}'
    argv = ["train", "--env", "sb3_emix.envs:simple_spread", "--env-kwargs", env_kwargs, "--timesteps", "50"]
    argv += ["--eval-episodes", "1", "--no-overlap-learning", "--output", str(tmp_path)]
    assert main(argv + (["--no-gif"] if no_gif else [])) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    gifs = list(tmp_path.glob("policy_episode0_return*.gif"))
    if no_gif:
        assert not gifs and summary["gif"] is None
    else:
        assert [g.name for g in gifs] == [summary["gif"]] and iio.imread(gifs[0]).shape[0] == 5


def run_folder(tmp_path, name: str, method: str, value: float, preset: str = "climbing", **extra):
    folder = tmp_path / name
    folder.mkdir()
    summary = {"method": method, "trained_return_mean": value, "preset": preset, "timesteps": 5000}
    summary.update(env="sb3_emix.envs:climbing_game", seed=0, trained_return_std=0.0, n_updates=1)
    summary.update(extra)
    (folder / "summary.json").write_text(json.dumps(summary))
    return folder


def test_compare_gives_iqm_intervals_and_the_probability_of_improvement():
    better = [5.0, 6.0, 7.0, 8.0, 9.0]
    worse = [0.0, 1.0, 2.0, 3.0, 4.0]
    result = compare({"QMIX": worse, "EMIX": better}, baseline="QMIX", task="t", reps=500)
    estimate, low, high = result["iqm"]["EMIX"]
    # IQM of five values: the mean of the middle ones (rliable trims a quarter on each side).
    assert estimate == pytest.approx(np.mean([6.0, 7.0, 8.0]), abs=0.5) and low <= estimate <= high
    assert result["improvement"]["EMIX"][0] == pytest.approx(1.0)  # every EMIX run beats every QMIX run
    assert "QMIX" not in result["improvement"]
    assert "| EMIX | 5 |" in comparison_table(result)
    with pytest.raises(ValueError, match="baseline 'VDN' is not among"):
        compare({"QMIX": worse}, baseline="VDN")


def test_compare_command_groups_run_folders_by_method_and_writes_one_figure(tmp_path, capsys):
    folders = [run_folder(tmp_path, f"q{i}", "QMIX", v) for i, v in enumerate([5.0, 7.0, 5.0])]
    folders += [run_folder(tmp_path, f"e{i}", "EMIX", v) for i, v in enumerate([7.0, 11.0, 7.0])]
    assert main(["compare", *map(str, folders), "--baseline", "QMIX", "--output", str(tmp_path / "c")]) == 0
    assert (tmp_path / "c" / "comparison.png").stat().st_size > 0
    out = capsys.readouterr().out
    assert "| EMIX | 3 |" in out and "(baseline)" in out
    assert scores_from_run_folders(folders) == (
        {"QMIX": [5.0, 7.0, 5.0], "EMIX": [7.0, 11.0, 7.0]},
        "climbing",
        "team return",
    )


def test_compare_ranks_smax_runs_by_their_win_rate(tmp_path, capsys):
    folders = [
        run_folder(tmp_path, f"{m}{i}", m, 10.0 - i, preset="smax-3m", trained_win_rate=w)
        for m, rates in (("QMIX", [0.25, 0.5]), ("EMIX", [0.75, 1.0]))
        for i, w in enumerate(rates)
    ]
    assert scores_from_run_folders(folders) == (
        {"QMIX": [25.0, 50.0], "EMIX": [75.0, 100.0]},
        "smax-3m",
        "win rate (%)",
    )
    assert main(["compare", *map(str, folders), "--baseline", "QMIX", "--output", str(tmp_path / "c")]) == 0
    assert "Final greedy win rate (%) of each run, smax-3m" in capsys.readouterr().out


def test_compare_with_one_run_of_a_method_says_how_to_train_another_seed(tmp_path, capsys):
    command = "sb3-emix train --preset climbing --method QMIX --output runs/q --overwrite --seed 0"
    folders = [run_folder(tmp_path, "q0", "QMIX", 5.0, command=command)]
    folders += [run_folder(tmp_path, f"e{i}", "EMIX", 7.0, seed=i) for i in range(2)]
    folders += [run_folder(tmp_path, "v0", "VDN", 3.0, seed=2)]
    assert main(["compare", *map(str, folders), "--output", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "each method needs at least 2 runs (seeds)" in err
    # The run's own command with the next seed and no --output (nor --overwrite): a folder of its own.
    assert "QMIX (one run, seed 0): `sb3-emix train --preset climbing --method QMIX --seed 1`" in err
    # Without a command line (a summary of an older or other writer): one from its preset and budget.
    assert "VDN (one run, seed 2): `sb3-emix train --preset climbing --method VDN --timesteps 5000 --seed 3`" in err
    assert "EMIX (one run" not in err and not (tmp_path / "c").exists()


def test_compare_refuses_runs_of_different_budgets(tmp_path):
    runs = [run_folder(tmp_path, "a", "QMIX", 1.0), run_folder(tmp_path, "b", "QMIX", 2.0, timesteps=100_000)]
    with pytest.raises(ValueError, match=r"different budgets \[5000, 100000\]"):
        scores_from_run_folders(runs)


def test_compare_refuses_folders_that_are_not_runs_or_mix_tasks(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["compare", str(tmp_path / "empty")]) == 2
    assert "has no summary.json" in capsys.readouterr().err
    mixed = [run_folder(tmp_path, "a", "QMIX", 1.0), run_folder(tmp_path, "b", "QMIX", 2.0, preset="penalty")]
    with pytest.raises(ValueError, match="different tasks"):
        scores_from_run_folders(mixed)


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """
    Two seeds of QMIX and of EMIX on 5-step simple_spread: two evaluations each, the first before
    the first gradient step (200 episodes) and the second after 200 of them.
    """
    root = tmp_path_factory.mktemp("runs")
    folders = []
    for method, seed in (("QMIX", 0), ("QMIX", 1), ("EMIX", 0), ("EMIX", 1)):
        folder = root / f"{method}{seed}"
        argv = ["train", "--preset", "simple_spread", "--env-kwargs", '{"max_cycles": 5}', "--timesteps", "2000"]
        argv += ["--n-envs", "4", "--eval-episodes", "3", "--learning-starts", "200", "--batch-size", "4", "--no-gif"]
        argv += ["--method", method, "--seed", str(seed), "--no-overlap-learning", "--output", str(folder)]
        assert main(argv) == 0
        folders.append(folder)
    return folders


def test_compare_writes_marl_eval_json_with_the_numbers_of_the_run_folders(tiny_runs, tmp_path, capsys):
    out = tmp_path / "marl_eval.json"
    assert main(["compare", *map(str, tiny_runs), "--marl-eval", str(out), "--output", str(tmp_path)]) == 0
    assert f"marl-eval JSON: {out} (4 runs; steps: each episode's return" in capsys.readouterr().out
    data = json.loads(out.read_text())
    # environment -> task -> algorithm -> seed_N -> step_k / absolute_metrics
    assert list(data) == ["mpe"] and list(data["mpe"]) == ["simple_spread"]
    algorithms = data["mpe"]["simple_spread"]
    assert sorted(algorithms) == ["EMIX", "QMIX"] and all(
        sorted(a) == ["seed_0", "seed_1"] for a in algorithms.values()
    )
    for folder in tiny_runs:
        summary = json.loads((folder / "summary.json").read_text())
        evaluations = np.load(folder / "evaluations.npz")
        run = algorithms[summary["method"]][f"seed_{summary['seed']}"]
        assert list(run) == ["step_0", "step_1", "absolute_metrics"]
        for k, steps in enumerate(evaluations["timesteps"]):
            step = run[f"step_{k}"]
            assert list(step) == ["step_count", "elapsed_time", "return"]
            assert type(step["step_count"]) is int and step["step_count"] == steps == 1000 * (k + 1)
            assert step["return"] == evaluations["results"][k].tolist() and len(step["return"]) == 3
            assert step["elapsed_time"] == evaluations["elapsed_s"][k] > 0
        assert run["step_0"]["return"] != run["step_1"]["return"]
        assert run["absolute_metrics"] == {"return": [summary["trained_return_mean"]]}


def test_marl_eval_json_has_win_rates_where_runs_have_them_and_is_written_with_one_run(tmp_path, capsys):
    folder = run_folder(tmp_path, "s", "EMIX (beta=0.02, n_target_mixers=3)", 12.0, preset="smax-3m", seed=4)
    summary = json.loads((folder / "summary.json").read_text())
    summary.update(env="sb3_emix.envs:smax", trained_win_rate=0.75)
    (folder / "summary.json").write_text(json.dumps(summary))
    results = np.array([[1.0, 3.0], [20.0, 18.0]])
    np.savez(folder / "evaluations.npz", timesteps=[500, 1000], results=results, successes=results > 10)
    out = tmp_path / "m.json"
    # One run cannot be compared, but marl-eval's file needs no two.
    assert main(["compare", str(folder), "--marl-eval", str(out), "--output", str(tmp_path)]) == 2
    assert "one run, seed 4" in capsys.readouterr().err
    run = json.loads(out.read_text())["smax"]["smax-3m"]["EMIX (beta=0.02; n_target_mixers=3)"]["seed_4"]
    # Without elapsed_s (a folder written before it was recorded) the steps have no elapsed_time.
    assert run["step_0"] == {"step_count": 500, "return": [1.0, 3.0], "win_rate": [0.0]}
    assert run["step_1"] == {"step_count": 1000, "return": [20.0, 18.0], "win_rate": [1.0]}
    assert run["absolute_metrics"] == {"return": [12.0], "win_rate": [0.75]}


def test_marl_eval_names_the_environment_by_the_module_of_the_env():
    assert environment_name("sb3_emix.envs:simple_spread") == "mpe"
    assert environment_name("sb3_emix.envs:smax") == "smax"
    assert environment_name("sb3_emix.envs:climbing_game") == "matrix_games"
    assert environment_name("mymodule:make_env") == "mymodule"
