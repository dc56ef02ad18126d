"""The ``sb3-emix`` command line, the presets and the examples, each run briefly."""

import contextlib
import csv
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3.common.vec_env import VecEnv

from sb3_emix import EMIX
from sb3_emix.mixers import MIXERS, VDNMixer
from sb3_emix.vec_env import check_team_vec_env
from sb3_emix.zoo import commands
from sb3_emix.zoo.cli import build_parser, main
from sb3_emix.zoo.presets import METHODS, PRESETS, build_team_env, get_preset, method_name
from sb3_emix.zoo.run import model_settings

REPO = Path(__file__).resolve().parents[1]
SUMMARY_KEYS = {
    "preset",
    "env",
    "timesteps",
    "seed",
    "wall_time_s",
    "untrained_return_mean",
    "untrained_return_std",
    "trained_return_mean",
    "trained_return_std",
    "settings",
}
# One thread: torch's default threading is far slower for these tiny networks on few cores.
SUBPROCESS_ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A tiny default-preset run in a fresh folder; small batches so it takes gradient steps."""
    cwd = tmp_path_factory.mktemp("cli")
    argv = ["train", "--timesteps", "600", "--eval-episodes", "2", "--learning-starts", "8", "--batch-size", "8"]
    stdout = io.StringIO()
    old_cwd = os.getcwd()
    os.chdir(cwd)  # to check the default run folder name
    try:
        with contextlib.redirect_stdout(stdout):
            code = main(argv)
    finally:
        os.chdir(old_cwd)
    return code, cwd / "runs" / "emix_simple_spread_seed0", stdout.getvalue()


def test_train_writes_run_folder(trained_run):
    code, out_dir, stdout = trained_run
    assert code == 0
    for name in ["model.zip", "progress.csv", "evaluations.npz", "learning_curve.png", "summary.json"]:
        assert (out_dir / name).is_file(), name
    summary = json.loads((out_dir / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["preset"] == "simple_spread" and summary["env"] == PRESETS["simple_spread"]["env"]
    # mpe2 1.2 renamed simple_spread_v3: the summary names the versioned module actually used.
    assert re.fullmatch(r"mpe2\.simple_spread_v[0-9]+", summary["env_module"])
    assert summary["timesteps"] == 600 and summary["seed"] == 0 and summary["wall_time_s"] > 0
    assert summary["settings"]["model_kwargs"]["batch_size"] == 8
    with (out_dir / "progress.csv").open() as file:
        updates = [float(row["train/n_updates"]) for row in csv.DictReader(file) if row.get("train/n_updates")]
    assert updates and max(updates) > 0
    assert re.search(r"untrained return -?\d+\.\d+ .* trained return -?\d+\.\d+ .*wall time", stdout.splitlines()[-1])


def test_a_run_too_short_to_train_says_so(tmp_path, capsys):
    # 5 one-step episodes, while the first gradient step needs 32 in the buffer.
    argv = ["train", "--preset", "climbing", "--timesteps", "5", "--eval-episodes", "1", "--output", str(tmp_path)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert re.search(r"run of 5 steps took no gradient step.*needs 32 episodes.*--learning-starts", out)
    assert "0 gradient steps" in out.splitlines()[-1]
    assert json.loads((tmp_path / "summary.json").read_text())["n_updates"] == 0


def test_a_custom_env_without_preset_gets_emix_defaults_and_says_so(tmp_path, monkeypatch, capsys):
    # Were the default preset's model settings kept for a custom env, this would leak into it.
    monkeypatch.setitem(PRESETS["simple_spread"], "model_kwargs", {"exploration_steps": 1234})
    argv = ["train", "--env", "sb3_emix.envs:climbing_game", "--timesteps", "5", "--eval-episodes", "1"]
    assert main([*argv, "--learning-starts", "4", "--output", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["preset"] is None and summary["settings_source"] == "EMIX defaults (no --preset)"
    model_settings = summary["settings"]["model_settings"]
    assert model_settings["exploration_steps"] == 50_000 and model_settings["learning_starts"] == 4
    assert model_settings["beta"] == 0.01 and "reward_aggregation" not in model_settings
    assert summary["settings"]["team_settings"] == {"black_death": False, "reward_aggregation": "sum"}
    assert "Settings: EMIX defaults (no --preset); overrides {'learning_starts': 4}" in capsys.readouterr().out


def test_a_preset_run_names_its_settings(trained_run):
    _, out_dir, stdout = trained_run
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["settings_source"] == "preset simple_spread"
    assert summary["settings"]["model_settings"]["batch_size"] == 8
    assert "Settings: preset simple_spread" in stdout


def test_a_run_that_fails_before_writing_leaves_no_run_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--env-kwargs", '{"no_such_kwarg": 1}']) == 2
    assert main(["train", "--env", "no_such_module:make"]) == 2
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "settings, name",
    [({}, "EMIX"), (METHODS["QMIX"], "QMIX"), (METHODS["TwinQMIX"], "TwinQMIX"), (METHODS["VDN"], "VDN")],
)
def test_the_method_is_named_from_its_settings(settings, name):
    assert method_name(model_settings(settings)) == name


def test_the_learning_curve_marks_the_final_greedy_evaluation_apart_from_evalcallbacks_last(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    from sb3_emix.evaluation import TeamEvaluation
    from sb3_emix.zoo.plotting import plot_learning_curve

    (tmp_path / "progress.csv").write_text("time/total_timesteps,rollout/ep_rew_mean\n1000,-150\n2000,-120\n")
    results = np.array([[-130.0, -120.0, -110.0], [-100.0, -97.3, -94.6]])  # EvalCallback's last: -97.3
    np.savez(tmp_path / "evaluations.npz", timesteps=np.array([1000, 2000]), results=results, successes=results < -100)
    figures = []
    monkeypatch.setattr(Figure, "savefig", lambda fig, *a, **kw: figures.append(fig))
    final = TeamEvaluation(return_mean=-109.7, return_std=4.0, win_rate=0.25, n_episodes=20)
    plot_learning_curve(tmp_path, -180.0, untrained_win_rate=0.0, final=final, final_step=2000)
    returns, wins = figures[0].axes
    legend = [t.get_text() for t in returns.get_legend().get_texts()]
    assert "greedy evaluations during training (EvalCallback, mean, std of 3 episodes)" in legend
    assert "final greedy evaluation (20 episodes): -109.7" in legend
    assert [t.get_text() for t in returns.texts] == ["-109.7"]  # the value beside its marker
    star = [line for line in returns.lines if line.get_marker() == "*"]
    assert len(star) == 1 and list(star[0].get_xdata()) == [2000] and list(star[0].get_ydata()) == [-109.7]
    assert "final greedy evaluation (20 episodes): 25.0%" in [t.get_text() for t in wins.get_legend().get_texts()]


def test_a_qmix_run_is_titled_and_summarised_as_qmix(tmp_path, monkeypatch):
    titles = []
    plot = commands.plot_learning_curve
    monkeypatch.setattr(
        commands, "plot_learning_curve", lambda *a, title, **kw: titles.append(title) or plot(*a, title=title, **kw)
    )
    argv = ["train", "--preset", "climbing", "--beta", "0", "--n-target-mixers", "1", "--timesteps", "5"]
    assert main([*argv, "--eval-episodes", "1", "--output", str(tmp_path)]) == 0
    assert titles == ["QMIX on climbing (seed 0)"]
    assert json.loads((tmp_path / "summary.json").read_text())["method"] == "QMIX"


@pytest.mark.parametrize("surprise_update", [None, "scaled"])
def test_surprise_update_reaches_the_model_and_is_left_to_emix_when_not_given(tmp_path, surprise_update):
    argv = ["train", "--preset", "climbing", "--timesteps", "5", "--eval-episodes", "1", "--output", str(tmp_path)]
    assert main(argv + (["--surprise-update", surprise_update] if surprise_update else [])) == 0
    settings = json.loads((tmp_path / "summary.json").read_text())["settings"]
    # Not given: not passed, so EMIX's own default applies (and stays its only owner).
    assert settings["model_kwargs"].get("surprise_update") == surprise_update
    expected = surprise_update or model_settings({})["surprise_update"]
    assert settings["model_settings"]["surprise_update"] == expected
    assert EMIX.load(tmp_path / "model.zip").policy.surprise_update == expected


def test_an_unknown_reading_on_the_command_line_is_refused_naming_the_choices(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--surprise-update", "detached"])
    err = capsys.readouterr().err
    assert "invalid choice: 'detached'" in err and "frozen" in err and "scaled" in err


def test_a_preset_file_with_an_unknown_reading_is_refused_naming_it(tmp_path, capsys):
    preset = get_preset("climbing")
    preset["model_kwargs"]["surprise_update"] = "detached"
    (tmp_path / "old.json").write_text(json.dumps(preset))
    argv = ["train", "--preset-file", str(tmp_path / "old.json"), "--timesteps", "5", "--output", str(tmp_path / "r")]
    assert main(argv) == 2
    assert "surprise_update must be one of ('frozen', 'scaled'), got 'detached'" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_mixer_choices_come_from_the_registry(monkeypatch):
    monkeypatch.setitem(MIXERS, "my_mixer", VDNMixer)
    assert build_parser().parse_args(["train", "--mixer", "my_mixer"]).mixer == "my_mixer"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--mixer", "no_such_mixer"])


def test_the_climbing_example_in_help_says_why_qmix_misses_the_optimum():
    # Without the why, "untrained 11 -> trained 5" reads as a regression of the code.
    epilog = build_parser().epilog
    example = epilog[epilog.index("--preset climbing") :].split("sb3-emix", 1)[0]
    assert "monotonic" in example.lower() and "11" in example


def test_an_env_module_in_the_working_directory_is_found(tmp_path, monkeypatch):
    # The sb3-emix script puts its own bin folder first on sys.path, not the working directory.
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", ".", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "my_cwd_env", raising=False)
    (tmp_path / "my_cwd_env.py").write_text("from toy_env import ToyEnv\n\n\ndef make():\n    return ToyEnv()\n")
    argv = ["train", "--env", "my_cwd_env:make", "--timesteps", "12", "--eval-episodes", "1", "--output", "run"]
    assert main(argv) == 0
    assert (tmp_path / "run" / "summary.json").is_file()
    sys.modules.pop("my_cwd_env", None)


def test_an_sb3_emix_folder_in_the_working_directory_does_not_reach_the_learner_process(tmp_path, monkeypatch):
    # The learner process is spawned with the parent's import path: the working directory on it
    # must not put a checkout of sb3_emix found there before the one that is running.
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", ".", str(tmp_path))])
    (tmp_path / "sb3_emix").mkdir()
    (tmp_path / "sb3_emix" / "__init__.py").write_text('raise ImportError("the working directory\'s sb3_emix")\n')
    argv = ["train", "--env", "toy_env:ToyEnv", "--timesteps", "60", "--eval-episodes", "1", "--output", "run"]
    assert main([*argv, "--overlap-learning", "--learning-starts", "2", "--batch-size", "2"]) == 0
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["overlap_learning"] is True


def test_the_main_job_logs_a_table_every_few_seconds_not_every_episode():
    # The default preset: 100,000 steps of 25-step episodes (4,000 episodes) in about 5 minutes:
    # 16 tables left a 3,000-step try without one; logging every 4 episodes (SB3's DQN) printed 1,000.
    args = build_parser().parse_args(["train"])
    episodes = PRESETS["simple_spread"]["timesteps"] // PRESETS["simple_spread"]["env_kwargs"]["max_cycles"]
    assert 40 <= episodes // args.log_interval <= 100


def test_help_shows_the_options_counted_in_episodes():
    train_help = build_parser()._subparsers._group_actions[0].choices["train"].format_help()
    assert re.search(r"--learning-starts.*episodes", train_help, re.S)
    assert re.search(r"--batch-size.*episodes", train_help, re.S)


def test_evaluate_prints_mean_and_std(trained_run, capsys):
    _, out_dir, _ = trained_run
    assert main(["evaluate", str(out_dir / "model.zip"), "--episodes", "2"]) == 0
    assert re.search(r"return -?\d+\.\d+ \+/- \d+\.\d+ \(2 episodes\)$", capsys.readouterr().out.strip())


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--env", "no_such_module:parallel_env"],
        ["train", "--env", "sb3_emix.envs:no_such_env"],
        ["train", "--env", "missing_colon"],
        ["train", "--preset", "no_such_preset"],
        ["train", "--env-kwargs", "{not json"],
        ["train", "--env-kwargs", '{"no_such_kwarg": 1}'],
        ["evaluate", "no_such_model.zip"],
    ],
)
def test_user_errors_exit_2_with_one_line(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("sb3-emix: error: ") and err.count("\n") == 1


def test_evaluate_on_another_env_exits_2(trained_run, capsys):
    _, out_dir, _ = trained_run
    assert main(["evaluate", str(out_dir / "model.zip"), "--preset", "climbing"]) == 2
    assert "trained on a different env" in capsys.readouterr().err


def test_evaluate_on_a_corrupt_file_says_only_what_helps(tmp_path, capsys):
    (tmp_path / "model.zip").write_bytes(b"not a zip")
    assert main(["evaluate", str(tmp_path / "model.zip"), "--preset", "climbing"]) == 2
    err = capsys.readouterr().err
    assert "corrupted or truncated" in err and "--preset" not in err and err.count("\n") == 1


def test_module_entry_point_exit_status():
    result = subprocess.run(
        [sys.executable, "-m", "sb3_emix.zoo.cli", "train", "--env", "no_such_module:env"],
        capture_output=True,
        text=True,
        env=SUBPROCESS_ENV,
        timeout=120,
    )
    assert result.returncode == 2 and "Traceback" not in result.stderr


def test_presets_lists_every_preset(capsys):
    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    for name, preset in PRESETS.items():
        assert name in out and preset["env"] in out


def test_get_preset_returns_a_copy_and_names_the_presets():
    preset = get_preset("climbing")
    assert {"env", "env_kwargs", "team_kwargs", "model_kwargs", "timesteps", "description"} <= set(preset)
    preset["model_kwargs"]["beta"] = 123.0
    assert "beta" not in PRESETS["climbing"]["model_kwargs"]
    with pytest.raises(KeyError, match="simple_spread"):
        get_preset("nope")


@pytest.mark.parametrize("name", PRESETS)
def test_preset_envs_build(name):
    module = PRESETS[name]["env"].split(":")[0]
    if name.startswith("lbf"):
        pytest.importorskip("lbforaging")
    if name.startswith("rware"):
        pytest.importorskip("rware")
    if name.startswith("smax"):
        pytest.importorskip("jaxmarl")
    pytest.importorskip(module)
    env = build_team_env(name, n_envs=2)
    assert isinstance(env, VecEnv) and env.num_envs == 2
    check_team_vec_env(env)
    env.close()


@pytest.mark.parametrize(
    "script, timesteps", [("train_simple_spread.py", 300), ("callbacks.py", 500), ("custom_env.py", 300)]
)
def test_example_runs(script, timesteps):
    result = subprocess.run(
        [sys.executable, str(REPO / "examples" / script), "--timesteps", str(timesteps)],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=SUBPROCESS_ENV,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]


def test_train_with_overlap_learning_takes_its_steps_in_the_learner_process(tmp_path):
    argv = ["train", "--preset", "climbing", "--timesteps", "60", "--eval-episodes", "1", "--learning-starts", "8"]
    assert main([*argv, "--batch-size", "8", "--overlap-learning", "--output", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["settings"]["model_settings"]["overlap_learning"] is True and summary["n_updates"] > 0
    assert summary["replay_ratio"] > 0
    assert EMIX.load(tmp_path / "model.zip").overlap_learning is True


def test_overlap_learning_off_the_cpu_is_refused_before_anything_runs(tmp_path, capsys, monkeypatch):
    # Where CUDA is missing SB3 maps "cuda" to the CPU: pretend it is there (nothing touches it).
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    argv = ["train", "--preset", "climbing", "--overlap-learning", "--device", "cuda"]
    assert main([*argv, "--output", str(tmp_path / "run")]) == 2
    assert "--overlap-learning needs --device cpu" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "flag, cores, expected", [(None, 2, True), (None, 1, False), ("--no-overlap-learning", 2, False)]
)
def test_the_main_job_overlaps_learning_by_default_on_a_cpu_with_two_cores(
    tmp_path, monkeypatch, flag, cores, expected
):
    monkeypatch.setattr(commands.os, "cpu_count", lambda: cores)
    argv = ["train", "--preset", "climbing", "--timesteps", "40", "--eval-episodes", "1", "--output", str(tmp_path)]
    assert main(argv + ([flag] if flag else [])) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["overlap_learning"] is expected
    assert EMIX.load(tmp_path / "model.zip").overlap_learning is expected


def _quick_train(tmp_path, *extra):
    argv = ["train", "--preset", "climbing", "--timesteps", "40", "--eval-episodes", "1", "--no-overlap-learning"]
    return main([*argv, "--learning-starts", "4", "--batch-size", "4", "--no-gif", *extra])


def test_train_names_its_folder_by_method_and_refuses_to_overwrite_an_earlier_run(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert _quick_train(tmp_path, "--method", "QMIX") == 0
    run = tmp_path / "runs" / "qmix_climbing_seed0"
    assert json.loads((run / "summary.json").read_text())["method"] == "QMIX"
    before = (run / "model.zip").read_bytes()
    capsys.readouterr()
    assert _quick_train(tmp_path, "--method", "QMIX") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds an earlier run: pass --overwrite to replace it, --resume" in err
    assert (run / "model.zip").read_bytes() == before  # nothing touched
    assert _quick_train(tmp_path) == 0 and (tmp_path / "runs" / "emix_climbing_seed0" / "model.zip").exists()
    (run / "policy_episode0_return5.00.gif").write_bytes(b"old")
    (run / "wandb" / "offline-run-1").mkdir(parents=True)
    assert _quick_train(tmp_path, "--method", "QMIX", "--overwrite", "--seed", "0") == 0
    assert not (run / "policy_episode0_return5.00.gif").exists()  # the old run's GIF went with it
    assert not (run / "wandb").exists()  # and so did its W&B log


def test_train_resume_continues_the_run_from_its_model_and_buffer(tmp_path, capsys):
    run = tmp_path / "run"
    assert _quick_train(tmp_path, "--output", str(run)) == 0
    first = json.loads((run / "summary.json").read_text())
    model = EMIX.load(run / "model.zip")
    assert model.num_timesteps == 40
    assert _quick_train(tmp_path, "--output", str(run), "--resume", "--timesteps", "80") == 0
    resumed = json.loads((run / "summary.json").read_text())
    assert "Resumed" in capsys.readouterr().out
    assert EMIX.load(run / "model.zip").num_timesteps == 80 and resumed["timesteps"] == 80
    assert resumed["n_updates"] > first["n_updates"]
    assert resumed["untrained_return_mean"] == first["untrained_return_mean"]
    evaluations = np.load(run / "evaluations.npz")
    assert list(evaluations["timesteps"]) == sorted(evaluations["timesteps"]) and evaluations["timesteps"][-1] == 80
    # Seconds of training at each evaluation (marl-eval's elapsed_time), going on across the resume.
    assert len(evaluations["elapsed_s"]) == len(evaluations["timesteps"]) and np.all(
        np.diff(evaluations["elapsed_s"]) > 0
    )
    steps = [
        int(r["time/total_timesteps"])
        for r in csv.DictReader((run / "progress.csv").open())
        if r.get("time/total_timesteps")
    ]
    assert steps == sorted(steps) and steps[0] <= 40 < steps[-1]


def test_without_a_replay_buffer_file_resume_continues_from_the_model_and_says_so(tmp_path, capsys):
    run = tmp_path / "run"
    assert _quick_train(tmp_path, "--output", str(run), "--no-replay-buffer") == 0
    assert (run / "model.zip").exists() and not (run / "replay_buffer.pkl").exists()
    capsys.readouterr()
    assert _quick_train(tmp_path, "--output", str(run), "--resume", "--timesteps", "80", "--no-replay-buffer") == 0
    out = capsys.readouterr().out
    assert "has no replay_buffer.pkl" in out and "continuing from the model alone" in out
    assert EMIX.load(run / "model.zip").num_timesteps == 80 and not (run / "replay_buffer.pkl").exists()


def test_train_logs_to_tensorboard_in_a_folder_named_after_the_run_and_resumes_there(tmp_path):
    event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    run, tensorboard_log = tmp_path / "run", tmp_path / "tb"
    # With overlap_learning the train/ values come from the learner process.
    assert (
        _quick_train(tmp_path, "--output", str(run), "--tensorboard-log", str(tensorboard_log), "--overlap-learning")
        == 0
    )
    assert (
        _quick_train(
            tmp_path, "--output", str(run), "--tensorboard-log", str(tensorboard_log), "--resume", "--timesteps", "80"
        )
        == 0
    )
    assert [folder.name for folder in tensorboard_log.iterdir()] == ["run_1"]
    events = event_accumulator.EventAccumulator(str(tensorboard_log / "run_1"))
    events.Reload()
    scalars = set(events.Tags()["scalars"])
    assert {"train/loss", "train/td_error_abs", "train/grad_norm", "rollout/exploration_rate"} <= scalars
    assert max(event.step for event in events.Scalars("train/loss")) == 80
    assert EMIX.load(run / "model.zip").tensorboard_log == str(tensorboard_log)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["settings"]["model_settings"]["tensorboard_log"] == str(tensorboard_log)


def test_train_logs_to_weights_and_biases_by_syncing_its_tensorboard_events(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    run = tmp_path / "run"
    assert _quick_train(tmp_path, "--output", str(run), "--wandb-project", "sb3-emix-tests") == 0
    (offline_run,) = (run / "wandb").glob("offline-run-*")  # the run W&B keeps for `wandb sync`
    (records,) = offline_run.glob("run-*.wandb")
    logged = records.read_bytes()
    for key in [b"train/loss", b"train/grad_norm", b"rollout/exploration_rate", b"trained_return_mean"]:
        assert key in logged, key
    assert b"run_1/train/loss" not in logged  # SB3's keys, not prefixed with the events' folder
    assert list((run / "tensorboard").iterdir())[0].name == "run_1"  # what W&B synced, in the run folder


def test_wandb_project_without_wandb_installed_is_refused_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb raises ImportError
    assert _quick_train(tmp_path, "--output", str(tmp_path / "run"), "--wandb-project", "p") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'pip install -e ".[wandb]"' in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--resume"], "holds no model.zip to continue"),
        (["--resume", "--overwrite"], "give --overwrite or --resume, not both"),
    ],
)
def test_train_resume_and_overwrite_mistakes_get_one_line(tmp_path, capsys, extra, message):
    assert _quick_train(tmp_path, "--output", str(tmp_path / "none"), *extra) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_train_into_a_file_gets_one_line(tmp_path, capsys):
    target = tmp_path / "a_file"
    target.write_text("x")
    assert _quick_train(tmp_path, "--output", str(target)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is a file, not a folder" in err and target.read_text() == "x"


@pytest.mark.parametrize("value", ["abc", "0", "-3", "1.5"])
def test_an_integer_flag_that_is_not_one_says_what_it_must_be(capsys, value):
    with pytest.raises(SystemExit):
        main(["train", "--timesteps", value])
    err = capsys.readouterr().err
    assert f"argument --timesteps: must be a positive integer, got '{value}'" in err and "_positive_int" not in err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train", "--threads", "0"], "argument --threads: must be a positive integer, got '0'"),
        (["evaluate", "model.zip", "--threads", "-2"], "argument --threads: must be a positive integer, got '-2'"),
        (["tune", "--threads", "0"], "argument --threads: must be a positive integer, got '0'"),
        (["train", "--device", "gpu0"], "argument --device: 'gpu0' is not a torch device"),
        (["train", "--num-cpus", "-1"], "argument --num-cpus: must be 0 or more, got '-1'"),
    ],
)
def test_bad_threads_devices_and_worker_counts_are_refused_before_anything_runs(capsys, argv, message):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_cuda_without_cuda_is_refused_rather_than_recorded_untruthfully(capsys, monkeypatch):
    # SB3 would train on the CPU while summary.json recorded "cuda".
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "--device", "cuda"])
    assert exit_info.value.code == 2 and "no CUDA device is available here" in capsys.readouterr().err


def test_ctrl_c_ends_train_with_one_line_naming_the_checkpoint_and_status_130(tmp_path):
    run = tmp_path / "run"
    argv = [sys.executable, "-m", "sb3_emix.zoo.cli", "train", "--preset", "climbing", "--timesteps", "20000"]
    argv += ["--eval-episodes", "1", "--no-overlap-learning", "--no-gif", "--output", str(run)]

    # As a terminal sends it: to a process with Python's own SIGINT handler. Under a background job
    # (CI runs its jobs with `&`) SIGINT is inherited ignored, and Python then installs none.
    def default_sigint() -> None:
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    process = subprocess.Popen(
        argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint
    )
    deadline = time.monotonic() + 300
    while not (run / "model.zip").exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)  # the first checkpoint, at the first evaluation
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=300)
    assert process.returncode == 130, err
    (line,) = err.strip().splitlines()
    assert line.startswith("Interrupted at ") and "of 20,000 steps: its checkpoint of step" in line
    assert line.endswith(f"--output {run} --resume") and "Traceback" not in err and "Exception ignored" not in err


@pytest.mark.parametrize("failure", [KeyboardInterrupt, RuntimeError])
def test_overwrite_keeps_the_earlier_run_until_the_new_one_has_a_checkpoint(tmp_path, monkeypatch, failure):
    run = tmp_path / "run"
    assert _quick_train(tmp_path, "--output", str(run)) == 0
    before = {path.name: path.read_bytes() for path in run.iterdir() if path.is_file()}

    def dies_before_its_first_checkpoint(*args, **kwargs):
        assert not (run / "model.zip").exists()  # set aside while the new run goes on
        raise failure("the new run ends here")

    monkeypatch.setattr(commands, "_learn_with_evaluations", dies_before_its_first_checkpoint)
    if failure is KeyboardInterrupt:
        assert _quick_train(tmp_path, "--output", str(run), "--overwrite", "--seed", "1") == 130
    else:
        with pytest.raises(RuntimeError):
            _quick_train(tmp_path, "--output", str(run), "--overwrite", "--seed", "1")
    assert {path.name: path.read_bytes() for path in run.iterdir() if path.is_file()} == before
    assert not (tmp_path / ".run.replaced").exists()
    monkeypatch.undo()
    assert _quick_train(tmp_path, "--output", str(run), "--overwrite", "--seed", "1") == 0
    assert json.loads((run / "summary.json").read_text())["seed"] == 1 and not (tmp_path / ".run.replaced").exists()


def test_a_non_finite_reward_from_the_cli_gets_one_line_and_the_folder_is_marked_failed(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(Path(__file__).parent)  # toy_env importable from the working directory
    run = tmp_path / "run"
    argv = ["train", "--env", "toy_env:ToyEnv", "--env-kwargs", '{"bad_reward_at": 3}', "--timesteps", "60"]
    assert main([*argv, "--eval-episodes", "1", "--no-overlap-learning", "--no-gif", "--output", str(run)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Agent 'agent_0' got a non-finite reward inf at step 3" in err
    assert "marked failed" in err
    assert (run / "FAILED.txt").exists() and not (run / "model.zip").exists() and not (run / "summary.json").exists()


def test_a_run_interrupted_between_checkpoints_and_resumed_is_the_uninterrupted_run(tmp_path, monkeypatch):
    # Episodes of 2-9 steps on 3 copies: every checkpoint (999, 1998, ...) cuts episodes in progress.
    monkeypatch.chdir(Path(__file__).parent)  # toy_env importable from the working directory
    argv = ["train", "--env", "toy_env:ToyEnv", "--env-kwargs", '{"random_length": true, "max_steps": 9}']
    argv += ["--n-envs", "3", "--timesteps", "4000", "--seed", "3", "--eval-episodes", "2", "--no-gif"]
    argv += ["--learning-starts", "4", "--batch-size", "4", "--no-overlap-learning"]
    assert main([*argv, "--output", str(tmp_path / "whole")]) == 0
    on_step, interrupts = EMIX._on_step, []

    def interrupted(self):  # a Ctrl-C between the checkpoints of steps 1,998 and 2,997
        on_step(self)
        if self.num_timesteps >= 2500 and not interrupts:
            interrupts.append(self.num_timesteps)
            raise KeyboardInterrupt

    monkeypatch.setattr(EMIX, "_on_step", interrupted)
    run = tmp_path / "run"
    assert main([*argv, "--output", str(run)]) == 130
    assert EMIX.load(run / "model.zip").num_timesteps == 1998
    monkeypatch.setattr(EMIX, "_on_step", on_step)
    assert main([*argv, "--output", str(run), "--resume"]) == 0

    whole, resumed = (json.loads((tmp_path / name / "summary.json").read_text()) for name in ("whole", "run"))
    for summary in (whole, resumed):
        del summary["wall_time_s"], summary["command"]
    assert resumed == whole
    evaluations = [dict(np.load(tmp_path / name / "evaluations.npz")) for name in ("whole", "run")]
    assert evaluations[0]["timesteps"].tolist() == [999, 1998, 2997, 3996]
    for key in evaluations[0].keys() - {"elapsed_s"}:
        np.testing.assert_array_equal(evaluations[1][key], evaluations[0][key], err_msg=key)

    def logged(name):  # progress.csv without the clock's columns
        rows = csv.DictReader((tmp_path / name / "progress.csv").open())
        clock = ("time/fps", "time/time_elapsed")
        return [{k: v for k, v in row.items() if k not in clock} for row in rows]

    assert logged("run") == logged("whole")
    models = [EMIX.load(tmp_path / name / "model.zip") for name in ("whole", "run")]
    assert models[0].num_timesteps == models[1].num_timesteps == 4002 and models[0].n_updates > 0
    for (key, ours), theirs in zip(models[0].policy.state_dict().items(), models[1].policy.state_dict().values()):
        assert torch.equal(ours, theirs), key


def test_a_setting_the_model_refuses_names_the_training_not_the_env(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(Path(__file__).parent)  # toy_env importable from the working directory
    argv = ["train", "--env", "toy_env:ToyEnv", "--beta", "-1", "--output", str(tmp_path / "run")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot train on 'toy_env:ToyEnv' with {}: beta must be >= 0" in err
    assert not (tmp_path / "run").exists()
