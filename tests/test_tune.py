"""``sb3-emix tune`` and the shared grid of ``benchmarks/learning.py`` on Optuna storages.

Tiny budgets on the climbing matrix game (one-step episodes), SQLite files in tmp_path; the
PostgreSQL variant runs when ``SB3_EMIX_TEST_POSTGRES_URL`` names a database it may fill.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from sb3_emix.zoo import cli
from sb3_emix.zoo.cli import main
from sb3_emix.zoo.presets import METHODS, get_preset, load_preset_file
from sb3_emix.zoo.tune import (
    PRUNERS,
    SAMPLERS,
    SEARCH_SPACES,
    TuneError,
    make_search_space,
    open_storage,
    optimize,
    trial_model_kwargs,
)
from sb3_emix.zoo.tune.space import EMIX_DEFAULTS
from sb3_emix.zoo.tune.study import retry_dead_trials

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
# A trial of a few seconds: 400 one-step episodes, two evaluations of two episodes.
TINY = ["--preset", "climbing", "--timesteps", "400", "--n-evaluations", "2", "--eval-episodes", "2"]
TINY_KWARGS = dict(timesteps=400, n_evaluations=2, eval_episodes=2, show_progress_bar=False)
POSTGRES_URL = os.environ.get("SB3_EMIX_TEST_POSTGRES_URL")

optuna.logging.set_verbosity(optuna.logging.WARNING)


def tune_worker(*args: str) -> subprocess.Popen:
    """``sb3-emix tune`` in a process of its own, as a worker on another machine would be."""
    argv = [sys.executable, "-m", "sb3_emix.zoo.cli", "tune", *TINY, *args]
    return subprocess.Popen(argv, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finished(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    return study.get_trials(states=(TrialState.COMPLETE, TrialState.PRUNED))


def assert_two_workers_share_the_trials(url: str, study_name: str, tmp_path: Path) -> None:
    n_trials = 6
    workers = [
        tune_worker("--n-trials", str(n_trials), "--storage", url, "--study-name", study_name, "--output", str(out))
        for out in (tmp_path / "a", tmp_path / "b")
    ]
    for worker in workers:
        output, _ = worker.communicate(timeout=600)
        assert worker.returncode == 0, output
    study = optuna.load_study(study_name=study_name, storage=url)
    done = finished(study)
    # n_trials is the study's total, shared: not n_trials per worker.
    assert len(done) == n_trials
    assert not study.get_trials(states=(TrialState.RUNNING, TrialState.WAITING))
    assert len({t.number for t in done}) == n_trials
    # Workers started together propose different settings (their samplers are seeded apart).
    assert len({json.dumps(t.params, sort_keys=True) for t in done}) == n_trials
    for out in (tmp_path / "a", tmp_path / "b"):
        assert load_preset_file(out / "best_preset.json")["env"] == "sb3_emix.envs:climbing_game"


def test_two_workers_on_one_sqlite_study_run_n_trials_between_them_and_none_twice(tmp_path):
    assert_two_workers_share_the_trials(f"sqlite:///{tmp_path / 'study.db'}", "shared", tmp_path)


@pytest.mark.skipif(not POSTGRES_URL, reason="set SB3_EMIX_TEST_POSTGRES_URL to a PostgreSQL database URL")
def test_two_workers_on_one_postgresql_study_run_n_trials_between_them_and_none_twice(tmp_path):
    # A fresh study name per run: the database outlives the test.
    assert_two_workers_share_the_trials(POSTGRES_URL, f"test-{uuid.uuid4().hex[:8]}", tmp_path)


def assert_a_killed_workers_trial_is_retried(url: str, study_name: str, tmp_path: Path) -> None:
    heartbeat = 1
    # Long enough to be caught mid-trial: 4 evaluations over 1200 steps.
    longer = ["--timesteps", "1200", "--n-evaluations", "4", "--heartbeat-interval", str(heartbeat)]
    common = ["--storage", url, "--study-name", study_name, "--output", str(tmp_path / "out"), *longer]
    victim = tune_worker("--n-trials", "2", *common)
    storage = open_storage(url)  # retries the table creation it may race the worker to
    deadline = time.monotonic() + 300
    running = None
    while running is None:
        assert victim.poll() is None and time.monotonic() < deadline, victim.communicate()[0]
        time.sleep(0.1)
        try:
            trials = optuna.load_study(study_name=study_name, storage=storage).get_trials(states=(TrialState.RUNNING,))
        except KeyError:  # the worker has not created the study yet
            continue
        # One evaluation reported: the trial is under way and its heartbeat is recorded.
        running = next((t for t in trials if t.intermediate_values), None)
    victim.send_signal(signal.SIGKILL)
    victim.communicate()
    # The storage judges a trial dead once its heartbeat is older than the grace period.
    time.sleep(2 * heartbeat + 1)

    survivor = tune_worker("--n-trials", "2", *common)
    output, _ = survivor.communicate(timeout=600)
    assert survivor.returncode == 0, output
    study = optuna.load_study(study_name=study_name, storage=url)
    assert study.trials[running.number].state == TrialState.FAIL
    retried = optuna.storages.RetryHeartbeatStaleTrialCallback.retried_trial_number
    retries = [t for t in study.trials if retried(t) == running.number]
    assert len(retries) == 1 and retries[0].state == TrialState.COMPLETE
    assert retries[0].params == running.params
    # The killed trial does not count: the study still ends with its two trials.
    assert len(finished(study)) == 2


@pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")
def test_a_worker_killed_mid_trial_leaves_the_study_usable_and_its_trial_retried(tmp_path):
    assert_a_killed_workers_trial_is_retried(f"sqlite:///{tmp_path / 'study.db'}", "kill", tmp_path)


@pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")
@pytest.mark.skipif(not POSTGRES_URL, reason="set SB3_EMIX_TEST_POSTGRES_URL to a PostgreSQL database URL")
def test_a_worker_killed_mid_trial_on_postgresql_leaves_the_study_usable_and_its_trial_retried(tmp_path):
    assert_a_killed_workers_trial_is_retried(POSTGRES_URL, f"kill-{uuid.uuid4().hex[:8]}", tmp_path)


@pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")
def test_a_worker_killed_and_restarted_at_once_leaves_the_study_complete_without_a_third_run(tmp_path):
    # Two workers start together; one is killed mid-trial and started again at once with the same
    # command. Its dead trial goes stale only 2 heartbeats (60 s) after its last one, later than the
    # other trials finish (seconds each): the two live workers must still finish the study.
    url, heartbeat, n_trials = f"sqlite:///{tmp_path / 'study.db'}", 30, 4
    longer = ["--timesteps", "600", "--n-evaluations", "3", "--heartbeat-interval", str(heartbeat)]
    command = ["--n-trials", str(n_trials), "--storage", url, "--study-name", "again", *longer]
    workers = [tune_worker(*command, "--output", str(tmp_path / name)) for name in ("a", "b")]
    storage = open_storage(url)
    deadline, victim_trial = time.monotonic() + 300, None
    while victim_trial is None:
        assert all(w.poll() is None for w in workers) and time.monotonic() < deadline
        time.sleep(0.1)
        try:
            trials = optuna.load_study(study_name="again", storage=storage).get_trials(states=(TrialState.RUNNING,))
        except KeyError:
            continue
        victim_trial = next((t for t in trials if t.intermediate_values), None)
    host = victim_trial.user_attrs["host"]
    victim = next(w for w in workers if host.endswith(f":{w.pid}"))
    victim.send_signal(signal.SIGKILL)
    victim.communicate()
    restarted = tune_worker(*command, "--output", str(tmp_path / "restarted"))
    for worker in [w for w in workers if w is not victim] + [restarted]:
        output, _ = worker.communicate(timeout=600)
        assert worker.returncode == 0, output
    study = optuna.load_study(study_name="again", storage=url)
    complete = study.get_trials(states=(TrialState.COMPLETE,))
    assert len(complete) == n_trials, [(t.number, t.state) for t in study.trials]
    assert not study.get_trials(states=(TrialState.RUNNING, TrialState.WAITING))
    assert len({json.dumps(t.params, sort_keys=True) for t in complete}) == n_trials  # none run twice
    assert study.trials[victim_trial.number].state == TrialState.FAIL
    retried = optuna.storages.RetryHeartbeatStaleTrialCallback.retried_trial_number
    assert [t.params for t in complete if retried(t) == victim_trial.number] == [victim_trial.params]
    assert f"the best of {n_trials} complete" in (tmp_path / "restarted" / "best_preset.json").read_text()


def short_study_with_a_failed_trial(tmp_path: Path) -> tuple[str, optuna.Study]:
    """A study of two trials with one complete and one failed (the dead worker's), nothing running."""
    tmp_path.mkdir(exist_ok=True)
    url = f"sqlite:///{tmp_path / 'short.db'}"
    study = optuna.create_study(storage=open_storage(url, heartbeat_interval=1), study_name="short")
    distribution = optuna.distributions.FloatDistribution(0.0, 1.0)
    for state, value in ((TrialState.COMPLETE, 1.0), (TrialState.FAIL, None)):
        trial = optuna.trial.create_trial(
            state=state, value=value, params={"x": 0.5}, distributions={"x": distribution}
        )
        study.add_trial(trial)
    return url, study


@pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")
def test_a_retry_queued_while_nothing_runs_keeps_the_worker_for_it(tmp_path):
    # Another worker has failed the dead trial and queued its retry, and has not started it:
    # nothing runs, but the study is not over, so this worker must not write its reports yet.
    _, study = short_study_with_a_failed_trial(tmp_path)
    study.enqueue_trial({"x": 0.5})
    assert retry_dead_trials(study, n_trials=2, heartbeat_interval=1)
    # A worker of a study with its trials finished goes, queued retry or not.
    assert not retry_dead_trials(study, n_trials=1, heartbeat_interval=1)


@pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")
def test_a_retry_queued_just_after_the_dead_trial_failed_keeps_the_worker_for_it(tmp_path):
    # Optuna fails a stale trial, then queues its retry: a worker that looks in between sees
    # nothing running nor waiting, and must look again before leaving.
    url, study = short_study_with_a_failed_trial(tmp_path)
    other_worker = optuna.load_study(study_name="short", storage=open_storage(url, heartbeat_interval=1))
    queue_later = threading.Timer(0.2, other_worker.enqueue_trial, args=({"x": 0.5},))
    queue_later.start()
    try:
        assert retry_dead_trials(study, n_trials=2, heartbeat_interval=1)
    finally:
        queue_later.join()
    # With nothing queued, it leaves after that second look, not at the grace period's end.
    _, study = short_study_with_a_failed_trial(tmp_path / "alone")
    start = time.monotonic()
    assert not retry_dead_trials(study, n_trials=2, heartbeat_interval=30)
    assert time.monotonic() - start < 30


def test_a_resumed_study_continues_its_trial_count(tmp_path):
    kwargs = dict(output=tmp_path, study_name="resume", seed=3, **TINY_KWARGS)
    study = optimize("climbing", n_trials=2, **kwargs)
    assert [t.number for t in finished(study)] == [0, 1]
    # The same command with a higher total runs only the trials missing, numbered on.
    study = optimize("climbing", n_trials=3, **kwargs)
    assert [t.number for t in finished(study)] == [0, 1, 2]
    # Run again with the total reached, it trains nothing and rewrites the reports.
    (tmp_path / "trials.csv").unlink()
    study = optimize("climbing", n_trials=3, **kwargs)
    assert len(study.trials) == 3
    assert (tmp_path / "trials.csv").read_text().count("\n") == 4  # header and three trials


@pytest.mark.filterwarnings("ignore:Heartbeat of storage is supposed to be used with Study.optimize")
def test_a_trial_started_once_the_study_has_its_trials_is_not_run(tmp_path):
    # Two workers that finish a trial at the same moment may each start one more: the trial
    # numbers decide, and the later trial ends without training.
    from sb3_emix.zoo.tune.study import TrialRun, _Objective, _StudyFull

    study = optimize("climbing", n_trials=0, output=tmp_path, **TINY_KWARGS)
    first, second = study.ask(), study.ask()  # the first still running
    run = TrialRun(n_trials=1, timesteps=400, n_evaluations=2, eval_episodes=2, seed=0, device="cpu")
    objective = _Objective(get_preset("climbing"), "EMIX", make_search_space("EMIX"), run)
    with pytest.raises(_StudyFull):
        objective(second)
    assert second.params == {} and "not_run" in second.user_attrs
    assert isinstance(objective(first), float)


def test_a_study_refuses_a_worker_with_other_settings(tmp_path, monkeypatch):
    kwargs = dict(output=tmp_path, study_name="settings", **TINY_KWARGS)
    optimize("climbing", n_trials=0, **kwargs)
    with pytest.raises(TuneError, match=r"other settings \(timesteps: study 400, this run 500"):
        optimize("climbing", n_trials=0, **{**kwargs, "timesteps": 500})
    # A worker whose EMIX has another default would train differently from the others.
    monkeypatch.setitem(EMIX_DEFAULTS, "gamma", 0.5)
    with pytest.raises(TuneError, match=r"other settings \(emix_defaults: "):
        optimize("climbing", n_trials=0, **kwargs)


@pytest.mark.parametrize(
    "name, text, message",
    [
        (
            "space.yaml",
            "lr: {type: float, low: 1.0e-4, high: 1.0e-3}",
            r"unknown parameter 'lr'; allowed: learning_rate",
        ),
        ("space.yaml", "batch_size: {type: integer, low: 8, high: 64}", r"batch_size: type must be one of float, int"),
        ("space.yaml", "learning_rate: {type: float, low: 0.1, high: 0.01}", r"low \(0.1\) must not exceed high"),
        ("space.yaml", "learning_rate: {type: float, low: 0, high: 0.01, log: true}", r"log needs low > 0"),
        ("space.yaml", "learning_rate: {type: float, lo: 0.1, high: 0.2}", r"unknown fields \['lo'\].*allowed: high"),
        ("space.yaml", "mixer: [qmix, attention]", r"'attention' is not allowed for mixer; allowed: qmix, vdn"),
        ("space.yaml", "gamma: {type: float, low: high, high: 1}", r"gamma: low must be a number, got 'high'"),
        ("space.yaml", "learning_rate: [1, 2", r"cannot be parsed"),
        ("space.json", '{"beta": {"type": "categorical", "choices": []}}', r"choices must be a non-empty list"),
        ("space.json", "[1, 2]", r"must hold a mapping"),
    ],
)
def test_a_bad_search_space_file_exits_2_naming_the_bad_entry_and_what_is_allowed(
    tmp_path, capsys, name, text, message
):
    path = tmp_path / name
    path.write_text(text)
    assert main(["tune", *TINY, "--search-space", str(path), "--output", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"sb3-emix: error: search-space file {path}") and err.count("\n") == 1, err
    assert __import__("re").search(message, err), err
    assert not (tmp_path / "out" / "study.db").exists()  # checked before a storage is opened


@pytest.mark.parametrize(
    "url, reason",
    [
        ("sqlite:////nonexistent-folder/study.db", "unable to open database file"),
        # Refused at once, or, where no PostgreSQL driver is installed, that said instead.
        ("postgresql://user:secret@127.0.0.1:1/optuna", ""),
        ("postgresql+pg8000://user:secret@127.0.0.1:1/optuna", "its database driver pg8000 is not installed"),
        ("nosuchdb://x", "nosuchdb"),
    ],
)
def test_an_unreachable_storage_exits_2_with_one_line(tmp_path, capsys, url, reason):
    assert main(["tune", *TINY, "--storage", url, "--output", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sb3-emix: error: cannot open storage ") and err.count("\n") == 1, err
    assert reason in err and "Traceback" not in err
    assert "secret" not in err  # the password stays out of logs
    assert not (tmp_path / "out").exists()  # no empty output folder left behind


def test_the_best_preset_written_by_tune_trains_with_train_preset_file(tmp_path, capsys):
    space = tmp_path / "space.json"
    # A fixed value, a policy setting and exploration_fraction all reach the preset.
    space.write_text(json.dumps({"gamma": 0.9, "mixer_embed_dim": [8], "exploration_fraction": [0.5]}))
    out = tmp_path / "tune"
    assert main(["tune", *TINY, "--n-trials", "2", "--search-space", str(space), "--output", str(out)]) == 0
    assert "2/2" in capsys.readouterr().err  # Optuna's progress bar of trials, as docs/tuning.md says
    assert {json.loads(f.read_text())["preset"] for f in out.glob("trials/*/summary.json")} == {"climbing"}
    for name in ("trials.csv", "best_preset.json", "optimization_history.png", "param_importances.png"):
        assert (out / name).is_file(), name
    study = optuna.load_study(study_name="EMIX_climbing", storage=f"sqlite:///{(out / 'study.db').resolve()}")
    best = study.best_trial
    preset = load_preset_file(out / "best_preset.json")
    assert preset["timesteps"] == 400 and preset["team_kwargs"] == {"reward_aggregation": "mean"}
    # The reading of the surprise term the beta was tuned under stays with it.
    assert preset["model_kwargs"]["surprise_update"] == EMIX_DEFAULTS["surprise_update"]

    run = tmp_path / "run"
    assert (
        main(["train", "--preset-file", str(out / "best_preset.json"), "--eval-episodes", "2", "--output", str(run)])
        == 0
    )
    summary = json.loads((run / "summary.json").read_text())
    settings = summary["settings"]["model_settings"]
    assert summary["timesteps"] == 400 and summary["settings_source"].startswith("preset file")
    assert settings["learning_rate"] == best.params["learning_rate"]
    assert settings["beta"] == best.params["beta"] and settings["n_target_mixers"] == best.params["n_target_mixers"]
    assert settings["gamma"] == 0.9 and settings["exploration_steps"] == 200
    assert settings["policy_kwargs"]["mixer_embed_dim"] == 8
    assert summary["settings"]["team_settings"]["reward_aggregation"] == "mean"


def test_preset_file_errors_exit_2_with_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"env": "sb3_emix.envs:climbing_game", "model_kwargs": {"lr": 0.1}}))
    assert main(["train", "--preset-file", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "model_kwargs has unknown keys ['lr']" in err and "learning_rate" in err and err.count("\n") == 1
    assert main(["train", "--preset", "climbing", "--preset-file", str(bad)]) == 2
    assert "not both" in capsys.readouterr().err
    for name, text in (("broken.json", '{"env": '), ("broken.yaml", "env: [1, 2")):
        (tmp_path / name).write_text(text)
        assert main(["train", "--preset-file", str(tmp_path / name)]) == 2
        err = capsys.readouterr().err
        assert f"preset file {tmp_path / name} cannot be parsed" in err and err.count("\n") == 1


def test_optimization_history_and_importances_need_complete_trials(tmp_path):
    # One trial: no importances (they compare trials), the rest written.
    optimize("climbing", n_trials=1, output=tmp_path, **TINY_KWARGS)
    assert (tmp_path / "optimization_history.png").is_file()
    assert not (tmp_path / "param_importances.png").exists()


def test_the_optimization_history_has_whole_trial_numbers_on_its_axis(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    ticks, save = {}, Figure.savefig

    def recording_savefig(fig, path, *args, **kwargs):
        fig.canvas.draw()
        ticks[Path(path).name] = [t for t in fig.axes[0].get_xticks() if fig.axes[0].get_xlim()[0] <= t]
        return save(fig, path, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", recording_savefig)
    optimize("climbing", n_trials=2, output=tmp_path, **TINY_KWARGS)
    assert ticks["optimization_history.png"] and all(float(t).is_integer() for t in ticks["optimization_history.png"])


def test_intermediate_values_give_each_trial_a_distinct_colour_in_the_lines_and_the_legend():
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    from sb3_emix.zoo.tune.report import plot_intermediate_values

    study = optuna.create_study(direction="maximize")
    for value in (1.0, 2.0, 3.0):
        study.add_trial(optuna.trial.create_trial(value=value, intermediate_values={100: value / 2, 200: value}))
    ax = plot_intermediate_values(study)
    lines = [to_hex(line.get_color()) for line in ax.lines]
    # tab10's first three hues (blue, orange, green), not tab20's blue and pale blue for trials 0 and 1.
    assert lines == [to_hex(c) for c in colormaps["tab10"].colors[:3]]
    assert [to_hex(h.get_color()) for h in ax.get_legend().legend_handles] == lines


def test_search_space_overrides_drop_fix_and_replace_entries():
    space = make_search_space("EMIX", {"beta": None, "gamma": 0.95, "batch_size": [8, 16], "n_target_mixers": 3})
    assert "beta" not in space.distributions and "n_target_mixers" not in space.distributions
    assert space.fixed == {"gamma": 0.95, "n_target_mixers": 3}
    assert space.distributions["batch_size"].choices == (8, 16)
    with pytest.raises(TuneError, match="exploration_fraction or exploration_steps"):
        make_search_space("EMIX", {"exploration_steps": 1000})


def test_each_method_searches_its_space_and_keeps_its_settings():
    # A QMIX study tunes QMIX: beta and the target mixers stay the method's.
    for method in ("QMIX", "TwinQMIX", "VDN"):
        assert not {"beta", "n_target_mixers"} & set(SEARCH_SPACES[method])
    assert "mixer_embed_dim" not in SEARCH_SPACES["VDN"]  # a sum has no embedding
    kwargs = trial_model_kwargs({"policy_kwargs": {"optimizer_class": "x"}}, "VDN", {"exploration_fraction": 0.25}, 800)
    assert kwargs == {**METHODS["VDN"], "exploration_steps": 200, "policy_kwargs": {"optimizer_class": "x"}}


def test_grid_sampler_needs_lists_of_choices(tmp_path):
    with pytest.raises(TuneError, match="--sampler grid needs.*learning_rate"):
        optimize("climbing", sampler="grid", output=tmp_path, **TINY_KWARGS)
    space = {name: None for name in SEARCH_SPACES["EMIX"]} | {"batch_size": [8, 16]}
    study = optimize("climbing", sampler="grid", search_space=space, n_trials=5, output=tmp_path, **TINY_KWARGS)
    # The grid has two cells: the study ends there, whatever n_trials says.
    assert sorted(t.params["batch_size"] for t in finished(study)) == [8, 16]


def test_tune_without_optuna_says_how_to_install_it(monkeypatch, capsys):
    import sb3_emix.zoo

    monkeypatch.setitem(sys.modules, "optuna", None)
    for name in [m for m in sys.modules if m.startswith("sb3_emix.zoo.tune")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.delattr(sb3_emix.zoo, "tune")  # else the import finds the package's attribute
    assert main(["tune"]) == 2
    assert 'needs Optuna: from a clone of sb3-emix, pip install -e ".[tune]"' in capsys.readouterr().err


def test_the_command_line_offers_the_modules_samplers_pruners_and_methods():
    tune_help = cli.build_parser()._subparsers._group_actions[0].choices["tune"]
    choices = {a.dest: a.choices for a in tune_help._actions if a.choices}
    assert choices["sampler"] == list(SAMPLERS) and choices["pruner"] == list(PRUNERS)
    assert choices["method"] == list(METHODS) == list(SEARCH_SPACES)


def test_open_storage_retries_the_table_creation_race_of_workers_started_together(tmp_path):
    url = f"sqlite:///{tmp_path / 'race.db'}"
    # Each process imports, says so, and opens the storage when released: all at the same moment.
    script = "import sys\nfrom sb3_emix.zoo.tune import open_storage\nprint(flush=True)\nsys.stdin.readline()\n"
    script += f"open_storage({url!r})"
    pipes = dict(stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    processes = [subprocess.Popen([sys.executable, "-c", script], env=ENV, **pipes) for _ in range(6)]
    for process in processes:
        process.stdout.readline()
    for process in processes:
        process.stdin.write("go\n")
        process.stdin.flush()
    assert [p.wait(timeout=300) for p in processes] == [0] * 6
    assert open_storage(url).get_all_studies() == []


POP_QUEUED = """
import json, sys, warnings
import optuna
from sb3_emix.zoo.tune import open_storage
warnings.simplefilter("ignore")
optuna.logging.set_verbosity(optuna.logging.ERROR)
study = optuna.load_study(study_name="queue", storage=open_storage(sys.argv[1]))
print(flush=True)
sys.stdin.readline()
popped, errors = [], []
while True:
    try:
        trial = study.ask()
        if "k" not in trial.user_attrs:  # the queue is empty: a new trial
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
            break
        popped.append(trial.user_attrs["k"])
        study.tell(trial, 1.0)
    except Exception as error:  # a trial another worker has finished
        errors.append(repr(error))
print(json.dumps([popped, errors]))
"""


def test_workers_taking_queued_trials_at_once_never_take_the_same_one(tmp_path):
    # Optuna reads that a queued trial waits, then marks it running; SQLite has no row lock, so
    # without a write lock from the start two workers took one trial and the second failed on
    # telling it (CI: "Cannot tell a COMPLETE trial"; 2-6 double takes of 30 in each of 3 runs).
    url, n_queued = f"sqlite:///{tmp_path / 'queue.db'}", 30
    study = optuna.create_study(storage=open_storage(url), study_name="queue")
    for k in range(n_queued):
        study.enqueue_trial({}, user_attrs={"k": k})
    pipes = dict(stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    processes = [subprocess.Popen([sys.executable, "-c", POP_QUEUED, url], env=ENV, **pipes) for _ in range(4)]
    for process in processes:
        process.stdout.readline()  # imported and connected
    for process in processes:
        process.stdin.write("go\n")
        process.stdin.flush()
    results = [json.loads(process.communicate(timeout=300)[0]) for process in processes]
    assert [errors for _, errors in results] == [[]] * 4
    assert sorted(k for popped, _ in results for k in popped) == list(range(n_queued))


@pytest.mark.parametrize("copy", [False, True], ids=["as opened", "unpickled"])
def test_a_sqlite_storage_transaction_holds_the_write_lock_from_its_start(tmp_path, copy):
    # What makes the test above pass on any schedule: a transaction that has only read already
    # keeps every other connection from writing. An unpickled storage (Optuna makes its engine
    # anew) too.
    import pickle
    import sqlite3

    path = tmp_path / "lock.db"
    storage = open_storage(f"sqlite:///{path}")
    if copy:
        storage = pickle.loads(pickle.dumps(storage))
    with storage.engine.connect() as connection:
        connection.exec_driver_sql("SELECT count(*) FROM trials")
        other = sqlite3.connect(path, timeout=0)
        with pytest.raises(sqlite3.OperationalError, match="locked"):
            other.execute("BEGIN IMMEDIATE")
        other.close()
    # Once it ends, others write again.
    other = sqlite3.connect(path, timeout=0)
    other.execute("BEGIN IMMEDIATE")
    other.rollback()
    other.close()


# The shared grid of benchmarks/learning.py (--storage).

GRID = [
    "--tasks", "climbing", "penalty", "--methods", "QMIX", "VDN", "--seeds", "0",
    "--timesteps", "200", "--eval-every", "100", "--eval-episodes", "2", "--heartbeat-interval", "2",
]  # fmt: skip


def grid_worker(url: str, out: Path, *args: str) -> subprocess.Popen:
    argv = [sys.executable, str(REPO / "benchmarks" / "learning.py"), *GRID, "--storage", url, "--out", str(out), *args]
    return subprocess.Popen(argv, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def load_learning():
    import importlib

    if str(REPO / "benchmarks") not in sys.path:
        sys.path.insert(0, str(REPO / "benchmarks"))  # the benchmark's modules import each other by name
    return importlib.import_module("learning"), importlib.import_module("learning_grid")


def test_two_grid_workers_run_every_cell_once_and_any_machine_writes_the_results(tmp_path):
    url = f"sqlite:///{tmp_path / 'grid.db'}"
    workers = [grid_worker(url, tmp_path / name) for name in ("a", "b")]
    for worker in workers:
        output, _ = worker.communicate(timeout=600)
        assert worker.returncode == 0, output
    study = optuna.load_study(study_name="learning", storage=url)
    complete = study.get_trials(states=(TrialState.COMPLETE,))
    cells = sorted(t.user_attrs["cell"] for t in complete)
    assert cells == sorted(f"{task}/{m}/seed0" for task in ("climbing", "penalty") for m in ("QMIX", "VDN"))
    # A machine that ran nothing writes the same CSVs and table from the storage.
    reader = grid_worker(url, tmp_path / "c", "--plot-only")
    output, _ = reader.communicate(timeout=600)
    assert reader.returncode == 0, output
    for task, method in [("climbing", "QMIX"), ("penalty", "VDN")]:
        ran = next(d for d in ("a", "b") if (tmp_path / d / "runs" / task / f"{method}_seed0.csv").exists())
        written = (tmp_path / "c" / "runs" / task / f"{method}_seed0.csv").read_text()
        assert written == (tmp_path / ran / "runs" / task / f"{method}_seed0.csv").read_text()
    assert (tmp_path / "c" / "learning.csv").read_text().count("\n") == 1 + 4 * 3  # 3 evaluations a run
    assert (tmp_path / "c" / "learning_climbing.png").is_file()
    assert "--storage sqlite:///" in (tmp_path / "c" / "results.md").read_text()


def test_a_cell_queued_twice_runs_once(tmp_path, monkeypatch):
    # Two workers that queue a missing cell at the same moment make two trials of it.
    learning, learning_grid = load_learning()
    url = f"sqlite:///{tmp_path / 'grid.db'}"
    specs = [learning.RunSpec("climbing", "QMIX", 0, 200, 100, 2, str(tmp_path))]
    study = learning.open_grid_study(url, "twice", specs, 2)
    for _ in range(2):
        study.enqueue_trial(
            {"task": "climbing", "method": "QMIX", "seed": 0}, user_attrs={"cell": "climbing/QMIX/seed0"}
        )
    learning_grid.grid_worker(url, "twice", specs, 2, "test")
    trials = optuna.load_study(study_name="twice", storage=url).trials
    assert [t.state for t in trials] == [TrialState.COMPLETE, TrialState.FAIL]
    assert trials[1].user_attrs["duplicate_of"] == 0 and "rows" not in trials[1].user_attrs


def test_a_grid_worker_with_another_grid_is_refused(tmp_path, capsys):
    learning, _ = load_learning()
    url = f"sqlite:///{tmp_path / 'grid.db'}"
    learning.open_grid_study(url, "g", [learning.RunSpec("climbing", "QMIX", 0, 200, 100, 2, str(tmp_path))], 2)
    argv = [*GRID[:-2], "--storage", url, "--study-name", "g", "--out", str(tmp_path), "--plot-only"]
    assert learning.main(argv) == 2
    assert "holds another grid" in capsys.readouterr().err


def test_tune_trials_take_their_gradient_steps_in_a_learner_process_where_each_has_two_cores(tmp_path, monkeypatch):
    import multiprocessing

    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    for extra, overlapped in (([], True), (["--n-jobs", "2", "--n-trials", "2"], False)):
        out = tmp_path / f"tune{len(extra)}"
        assert main(["tune", *TINY, "--n-trials", "1", *extra, "--output", str(out)]) == 0
        study = optuna.load_study(study_name="EMIX_climbing", storage=f"sqlite:///{(out / 'study.db').resolve()}")
        assert [t.user_attrs["overlap_learning"] for t in finished(study)] == [overlapped] * len(finished(study))
    # Each trial's learner process ends with its trial.
    assert not [p for p in multiprocessing.active_children() if p.is_alive()]


def test_each_complete_trial_writes_a_run_summary_that_compare_reads(tmp_path):
    from sb3_emix.zoo.compare import scores_from_run_folders
    from sb3_emix.zoo.run import RunSummary

    study = optimize("climbing", n_trials=2, output=tmp_path, study_name="summaries", seed=3, **TINY_KWARGS)
    complete = [t for t in finished(study) if t.state == TrialState.COMPLETE]
    folders = sorted((tmp_path / "trials").iterdir())
    assert [f.name for f in folders] == [str(t.number) for t in complete] and complete
    summaries = [RunSummary.read(folder) for folder in folders]
    for summary, trial in zip(summaries, complete):
        assert summary.preset == "climbing" and summary.task == "climbing"  # as sb3-emix train records it
        assert summary.trained_return_mean == pytest.approx(trial.value)
        assert summary.method == trial.user_attrs["method"]
        assert summary.settings["params"] == json.loads(json.dumps(trial.params))
    scores, task, metric = scores_from_run_folders(folders)
    expected: dict[str, list[float]] = {}
    for summary in summaries:
        expected.setdefault(summary.method, []).append(summary.trained_return_mean)
    assert scores == expected and metric == "team return"
