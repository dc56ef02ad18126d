"""A model from someone else: ``EMIX.load(safe=True)`` and ``load_from_hub`` unpickle nothing.

SB3 pickles some attributes into the zip's ``data``; a crafted zip puts a payload there. These
tests craft such zips: the payload must not run, and what cannot be rebuilt is refused by name.
"""

from __future__ import annotations

import base64
import json
import pathlib
import zipfile

import cloudpickle
import numpy as np
import pytest
import torch as th
from conftest import toy_model
from toy_env import ToyEnv

from sb3_emix import EMIX


class Payload:
    """Unpickling it creates ``marker``: the code a crafted model runs when loaded."""

    def __init__(self, marker: pathlib.Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def crafted(source: pathlib.Path, target: pathlib.Path, edit) -> pathlib.Path:
    """A copy of the saved model ``source`` whose ``data`` JSON ``edit`` changed."""
    with zipfile.ZipFile(source) as original, zipfile.ZipFile(target, "w") as copy:
        for item in original.infolist():
            content = original.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                edit(data)
                content = json.dumps(data).encode()
            copy.writestr(item, content)
    return target


def pickled(value) -> dict:
    return {":type:": "<class 'object'>", ":serialized:": base64.b64encode(cloudpickle.dumps(value)).decode()}


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> tuple[pathlib.Path, EMIX]:
    model = toy_model(policy_kwargs={"optimizer_class": th.optim.Adam})
    model.learn(120)
    path = tmp_path_factory.mktemp("saved") / "model.zip"
    model.save(path)
    return path, model


def test_a_safe_load_gives_the_model_an_ordinary_load_gives(saved):
    path, model = saved
    safe, ordinary = EMIX.load(path, safe=True), EMIX.load(path)
    for key, value in ordinary.policy.state_dict().items():
        assert th.equal(safe.policy.state_dict()[key], value), key
    assert safe.observation_space == ordinary.observation_space and safe.action_space == ordinary.action_space
    assert safe.train_freq == ordinary.train_freq and safe.policy.optimizer_class is th.optim.Adam
    assert safe._exploration_rng.random() == ordinary._exploration_rng.random()
    assert list(safe.ep_info_buffer) == list(ordinary.ep_info_buffer) and len(safe.ep_info_buffer) > 0
    safe.set_env(ToyEnv())
    safe.learn(30, reset_num_timesteps=False)  # it trains on
    assert safe._n_updates > model._n_updates


def test_a_payload_in_a_pickled_entry_does_not_run_on_a_safe_load(saved, tmp_path):
    path, _ = saved
    marker = tmp_path / "ran"

    def edit(data):
        data["observation_space"] = pickled(Payload(marker))

    bad = crafted(path, tmp_path / "bad.zip", edit)
    loaded = EMIX.load(bad, safe=True)  # the space is rebuilt from the plain record instead
    assert not marker.exists() and loaded.observation_space == EMIX.load(path, safe=True).observation_space
    try:  # the test can fail: an ordinary load runs the payload (and then fails on what it returned)
        EMIX.load(bad)
    except (AttributeError, TypeError, ValueError):
        pass
    assert marker.exists()


def test_a_pickled_entry_the_record_cannot_replace_is_refused_by_name(saved, tmp_path):
    path, _ = saved
    marker = tmp_path / "ran"
    bad = crafted(path, tmp_path / "bad.zip", lambda data: data.update(evil=pickled(Payload(marker))))
    with pytest.raises(ValueError, match="the entry 'evil' of its data is a pickled Python object"):
        EMIX.load(bad, safe=True)
    assert not marker.exists()


def test_a_class_outside_the_package_is_not_imported_by_a_safe_load(saved, tmp_path):
    path, _ = saved

    def edit(data):
        data["_plain_record"]["policy_class"] = "os:system"

    with pytest.raises(ValueError, match="does not import 'os:system'"):
        EMIX.load(crafted(path, tmp_path / "bad.zip", edit), safe=True)


def test_a_model_without_the_plain_record_is_refused_by_a_safe_load(saved, tmp_path):
    path, _ = saved
    bad = crafted(path, tmp_path / "old.zip", lambda data: data.pop("_plain_record"))
    with pytest.raises(ValueError, match="no plain record of its pickled entries"):
        EMIX.load(bad, safe=True)
    assert isinstance(EMIX.load(bad), EMIX)  # trusted, it still loads


def test_load_from_hub_never_unpickles(saved, tmp_path, monkeypatch):
    hub = pytest.importorskip("huggingface_hub")
    from sb3_emix.zoo.hub import load_from_hub

    path, _ = saved
    marker = tmp_path / "ran"
    bad = crafted(path, tmp_path / "model.zip", lambda data: data.update(evil=pickled(Payload(marker))))
    monkeypatch.setattr(hub, "hf_hub_download", lambda repo_id, filename, **kwargs: str(bad))
    with pytest.raises(ValueError, match="'evil'"):
        load_from_hub("someone/model")
    assert not marker.exists()
    good = crafted(path, tmp_path / "good.zip", lambda data: None)
    monkeypatch.setattr(hub, "hf_hub_download", lambda repo_id, filename, **kwargs: str(good))
    assert np.array_equal(
        load_from_hub("someone/model").policy.agent.fc1.weight.detach(),
        EMIX.load(path).policy.agent.fc1.weight.detach(),
    )
