"""Sharing a run on the Hugging Face Hub (``sb3-emix push``, ``sb3_emix.zoo.hub``).

The folder that would be uploaded is built and read back for real; only the three calls that
would reach the Hub (``HfApi.create_repo``, ``HfApi.upload_folder``, ``hf_hub_download``) are
replaced by a folder per repo.
"""

from __future__ import annotations

import json
import re
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import spread_env

from sb3_emix import EMIX, make_team_vec_env
from sb3_emix.zoo.cli import main
from sb3_emix.zoo.presets import load_preset_file
from sb3_emix.zoo.run import RunSummary

hub = pytest.importorskip("huggingface_hub", reason='the hub extra (pip install -e ".[hub]")')
from sb3_emix.zoo.hub import load_from_hub  # noqa: E402

ENV_KWARGS = '{"N": 3, "local_ratio": 0.0, "max_cycles": 5, "continuous_actions": false}'
REPO = "someone/emix-spread"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A finished run of ``sb3-emix train`` with gradient steps, a GIF and a learning curve."""
    folder = tmp_path_factory.mktemp("run") / "emix_spread_seed0"
    argv = ["train", "--env", "sb3_emix.envs:simple_spread", "--env-kwargs", ENV_KWARGS, "--timesteps", "100"]
    argv += ["--learning-starts", "4", "--batch-size", "4", "--eval-episodes", "2", "--no-overlap-learning"]
    assert main([*argv, "--output", str(folder)]) == 0
    return folder


@pytest.fixture(autouse=True)
def staging_in_tmp_path(tmp_path, monkeypatch):
    """Dry runs leave their staged folder for people to read: here, in the test's own folder."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))


@pytest.fixture
def fake_hub(tmp_path, monkeypatch):
    """The Hub's network calls served from ``tmp_path/hub/<repo id>``; returns that folder and the calls made."""
    store, calls = tmp_path / "hub", []

    def create_repo(self, repo_id, *, private=None, exist_ok=False, repo_type=None, **kwargs):
        calls.append(("create_repo", repo_id, {"private": private, "exist_ok": exist_ok, "repo_type": repo_type}))
        (store / repo_id).mkdir(parents=True, exist_ok=exist_ok)
        return hub.RepoUrl(f"https://huggingface.co/{repo_id}")

    def upload_folder(self, *, repo_id, folder_path, commit_message=None, delete_patterns=None, **kwargs):
        calls.append(("upload_folder", repo_id, {"commit_message": commit_message, "folder_path": folder_path}))
        for pattern in delete_patterns or []:
            for old in (store / repo_id).glob(pattern):
                old.unlink()
        shutil.copytree(folder_path, store / repo_id, dirs_exist_ok=True)

    def hf_hub_download(repo_id, filename, *, revision=None, **kwargs):
        calls.append(("hf_hub_download", repo_id, {"filename": filename, "revision": revision}))
        return str(store / repo_id / filename)

    monkeypatch.setattr(hub.HfApi, "create_repo", create_repo)
    monkeypatch.setattr(hub.HfApi, "upload_folder", upload_folder)
    monkeypatch.setattr(hub, "hf_hub_download", hf_hub_download)
    return store, calls


def dry_run(run_dir, capsys):
    """``sb3-emix push --dry-run``: the staged folder and the file names it printed."""
    assert main(["push", str(run_dir), "--repo-id", REPO, "--dry-run"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    folder, files = re.fullmatch(r"Staged for \S+ in (\S+) \(nothing uploaded\): (.*)", line).groups()
    return Path(folder), files.split(", ")


def front_matter(card: str) -> dict:
    head, sep, _ = card.removeprefix("---\n").partition("\n---\n")
    assert card.startswith("---\n") and sep
    return yaml.safe_load(head)


def test_a_dry_run_stages_every_file_and_uploads_nothing(run_dir, fake_hub, capsys):
    store, calls = fake_hub
    folder, files = dry_run(run_dir, capsys)
    assert folder.parent == Path(tempfile.gettempdir())
    summary = RunSummary.read(run_dir)
    gif = summary.gif
    assert gif and (run_dir / gif).is_file()
    expected = ["README.md", "model.zip", "summary.json", "preset.json", "results.json", gif, "learning_curve.png"]
    assert files == expected and sorted(p.name for p in folder.iterdir()) == sorted(expected)
    for name in ("model.zip", "summary.json", gif, "learning_curve.png"):
        assert (folder / name).read_bytes() == (run_dir / name).read_bytes()
    assert calls == [] and not store.exists()


def test_results_json_is_the_summarys_greedy_evaluation(run_dir, capsys, tmp_path):
    folder, _ = dry_run(run_dir, capsys)
    summary = json.loads((run_dir / "summary.json").read_text())
    results = json.loads((folder / "results.json").read_text())
    assert results["mean_reward"] == summary["trained_return_mean"]
    assert results["std_reward"] == summary["trained_return_std"]
    assert results["n_evaluation_episodes"] == summary["settings"]["eval_episodes"] == 2
    assert results["env_id"] == "simple_spread" and results["env"] == summary["env"]
    assert "win_rate" not in results  # mpe2 reports no wins

    # A run that learned, on an env that reports wins (SMAX's), as its summary.json says.
    won = tmp_path / "won"
    shutil.copytree(run_dir, won)
    evaluations = {"untrained_return_mean": -3.5, "untrained_return_std": 1.0, "untrained_win_rate": 0.0}
    evaluations.update(trained_return_mean=12.25, trained_return_std=0.5, trained_win_rate=0.75)
    (won / "summary.json").write_text(json.dumps({**summary, **evaluations}))
    folder, _ = dry_run(won, capsys)
    results = json.loads((folder / "results.json").read_text())
    assert (results["mean_reward"], results["std_reward"], results["win_rate"]) == (12.25, 0.5, 0.75)
    card = (folder / "README.md").read_text()
    metrics = front_matter(card)["model-index"][0]["results"][0]["metrics"]
    assert [(m["type"], m["value"]) for m in metrics] == [("mean_reward", "12.25 +/- 0.50"), ("win_rate", 0.75)]
    assert "| before training | -3.50 +/- 1.00 | 0.0% |\n| after training | 12.25 +/- 0.50 | 75.0% |" in card


def test_the_model_card_has_the_metadata_the_hub_reads(run_dir, capsys):
    folder, _ = dry_run(run_dir, capsys)
    card = (folder / "README.md").read_text()
    summary = RunSummary.read(run_dir)
    meta = front_matter(card)
    assert meta["library_name"] == "stable-baselines3"
    tags = {"sb3_emix", "multi-agent", "pettingzoo", "reinforcement-learning", "deep-reinforcement-learning"}
    assert tags | {"EMIX", "simple_spread"} <= set(meta["tags"])
    (entry,) = meta["model-index"]
    assert entry["name"] == "EMIX"
    (result,) = entry["results"]
    assert result["task"]["type"] == "reinforcement-learning" and result["dataset"]["name"] == "simple_spread"
    mean_reward = f"{summary.trained_return_mean:.2f} +/- {summary.trained_return_std:.2f}"
    assert result["metrics"] == [
        {"type": "mean_reward", "value": mean_reward, "name": "mean_reward", "verified": False}
    ]
    # huggingface_hub's own parser (the Hub's) reads the same evaluation.
    parsed = hub.ModelCard(card).data
    assert parsed.eval_results[0].metric_value == mean_reward and parsed.library_name == "stable-baselines3"
    assert summary.command in card and f"![A greedy episode]({summary.gif})" in card
    # RL Zoo's cards list the hyperparameters: every model setting, one row each.
    assert "## Hyperparameters" in card and "| `target_update_interval` | `200` |" in card
    assert all(f"| `{key}` |" in card for key in summary.settings["model_settings"])
    assert f'load_from_hub("{REPO}")' in card


def test_preset_json_trains_the_runs_settings_again(run_dir, capsys):
    folder, _ = dry_run(run_dir, capsys)
    settings = RunSummary.read(run_dir).settings
    preset = load_preset_file(folder / "preset.json")
    assert preset["env"] == "sb3_emix.envs:simple_spread" and preset["timesteps"] == 100
    assert preset["env_kwargs"] == settings["env_kwargs"] and preset["model_kwargs"] == settings["model_kwargs"]
    assert preset["model_kwargs"] == {"learning_starts": 4, "batch_size": 4}
    assert preset["team_kwargs"] == settings["team_settings"]


def test_a_pushed_run_loads_back_and_acts_as_the_original(run_dir, fake_hub, capsys):
    store, calls = fake_hub
    argv = ["push", str(run_dir), "--repo-id", REPO, "--private", "--commit-message", "first run"]
    assert main(argv) == 0
    assert f"to https://huggingface.co/{REPO}" in capsys.readouterr().out
    assert calls[0] == ("create_repo", REPO, {"private": True, "exist_ok": True, "repo_type": "model"})
    assert calls[1][:2] == ("upload_folder", REPO) and calls[1][2]["commit_message"] == "first run"
    assert not calls[1][2]["folder_path"].exists()  # the staging folder of a real push is removed
    assert (store / REPO / "model.zip").read_bytes() == (run_dir / "model.zip").read_bytes()

    original, loaded = EMIX.load(run_dir / "model.zip"), load_from_hub(REPO)
    assert calls[-1] == ("hf_hub_download", REPO, {"filename": "model.zip", "revision": None})
    assert original._n_updates > 0 and isinstance(loaded, EMIX)
    env = make_team_vec_env(spread_env(max_cycles=5))
    obs, starts, states = env.reset(), np.ones(1, dtype=bool), [None, None]
    for _ in range(12):  # past an episode's end, so the hidden state is reset too
        (a, states[0]), (b, states[1]) = (
            model.predict(obs, state, episode_start=starts, deterministic=True)
            for model, state in zip((original, loaded), states)
        )
        assert np.array_equal(a, b)
        obs, _, starts, _ = env.step(a)
    env.close()


def test_the_model_cards_usage_runs_as_written(run_dir, fake_hub, capsys):
    assert main(["push", str(run_dir), "--repo-id", REPO]) == 0
    store, _ = fake_hub
    card = (store / REPO / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", card, re.S).group(1)
    exec(compile(code, "model card", "exec"), {"__name__": "__main__"})
    assert re.search(r"return -?[0-9.]+ \+/- [0-9.]+ \(10 episodes\)", capsys.readouterr().out)


def test_a_second_push_replaces_the_earlier_gif(run_dir, fake_hub, tmp_path, capsys):
    store, _ = fake_hub
    assert main(["push", str(run_dir), "--repo-id", REPO]) == 0
    retrained = tmp_path / "retrained"
    shutil.copytree(run_dir, retrained)
    summary = json.loads((retrained / "summary.json").read_text())
    (retrained / summary["gif"]).rename(retrained / "policy_episode0_return-1.00.gif")
    (retrained / "summary.json").write_text(json.dumps({**summary, "gif": "policy_episode0_return-1.00.gif"}))
    assert main(["push", str(retrained), "--repo-id", REPO]) == 0
    assert [p.name for p in (store / REPO).glob("*.gif")] == ["policy_episode0_return-1.00.gif"]


def test_without_huggingface_hub_the_error_names_the_extra(run_dir, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "huggingface_hub", None)
    assert main(["push", str(run_dir), "--repo-id", REPO, "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'pip install -e ".[hub]"' in err
    with pytest.raises(ImportError, match=r'pip install -e "\.\[hub\]"'):
        load_from_hub(REPO)


@pytest.mark.parametrize(
    ("files", "message"),
    [(None, r"is not a folder"), ([], r"holds no model\.zip"), (["model.zip"], r"has no summary\.json")],
    ids=["absent", "empty", "no-summary"],
)
def test_a_folder_that_is_not_a_finished_run_is_refused_in_one_line(tmp_path, fake_hub, capsys, files, message):
    folder = tmp_path / "run"
    if files is not None:
        folder.mkdir()
        for name in files:
            (folder / name).write_bytes(b"")
    assert main(["push", str(folder), "--repo-id", REPO]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and re.search(message, err)
    assert fake_hub[1] == []


@pytest.mark.parametrize("repo_id", ["emix-spread", "some one/emix", "a/b/c"])
def test_a_repo_id_that_is_not_user_slash_name_is_refused_in_one_line(run_dir, fake_hub, capsys, repo_id):
    assert main(["push", str(run_dir), "--repo-id", repo_id, "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--repo-id {repo_id!r}" in err
    assert fake_hub[1] == []


def test_a_hub_that_cannot_be_reached_fails_in_one_line(run_dir, monkeypatch, capsys):
    # Nothing listens on port 9 of this machine: huggingface_hub's own request fails to connect.
    monkeypatch.setattr(hub.constants, "ENDPOINT", "http://127.0.0.1:9")
    monkeypatch.setenv("HF_TOKEN", "hf_not_a_token")
    assert main(["push", str(run_dir), "--repo-id", REPO]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"sb3-emix: error: cannot push to {REPO}:")
    assert "the Hub could not be reached: check the network connection" in err and "token" not in err.split("(")[-1]
