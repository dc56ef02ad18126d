"""Loading a model without unpickling anything: for models from people you do not know.

SB3 writes the attributes it cannot put in JSON (the policy class, the spaces, the schedule, a
numpy generator) as cloudpickle inside the zip's ``data``, and ``load`` unpickles them: a crafted
zip runs its code right there. EMIX's ``save`` also writes every one of those attributes as plain
JSON (:func:`plain_record`); a safe load (``EMIX.load(path, safe=True)``, and always
:func:`sb3_emix.zoo.hub.load_from_hub`) rebuilds them from that record and hands them to SB3 as
``custom_objects``, which SB3 uses *instead of* unpickling (``save_util.json_to_data``). The
networks' tensors are read by ``torch.load(weights_only=True)`` either way. Anything pickled that
the record cannot replace is refused, by name, before SB3 reads the file.

A class named in the record (the policy, the buffer, an optimizer, a mixer) is taken only from
the modules in :data:`ALLOWED_MODULES`, so a record cannot make the load import arbitrary code.
"""

from __future__ import annotations

import collections
import importlib
import io
import json
import pathlib
import zipfile
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

# Where a safely loaded model's classes may come from (the package itself and torch's optimizers).
ALLOWED_MODULES = ("sb3_emix.policies", "sb3_emix.buffers", "sb3_emix.mixers", "torch.optim")
# The saved attribute holding the plain record.
RECORD = "_plain_record"


def class_name(cls: type) -> str:
    """
    ``"module:qualname"`` of a class, as the record writes it.

    :param cls: the class
    :return: its name
    """
    return f"{cls.__module__}:{cls.__qualname__}"


def allowed_class(name: str, entry: str) -> type:
    """
    The class a record names, from :data:`ALLOWED_MODULES` only.

    :param name: ``"module:qualname"``
    :param entry: the saved attribute it is for, for the message
    :return: the class
    """
    module_name, _, attr = name.partition(":")
    if not any(module_name == allowed or module_name.startswith(f"{allowed}.") for allowed in ALLOWED_MODULES):
        raise ValueError(
            f"A safe load does not import {name!r} (the saved {entry!r}): only classes of "
            f"{', '.join(ALLOWED_MODULES)} are loaded safely. Load with safe=False only if you trust the file."
        )
    value: Any = importlib.import_module(module_name)
    for part in attr.split("."):
        value = getattr(value, part)
    if not isinstance(value, type):
        raise ValueError(f"The saved {entry!r} names {name!r}, which is not a class.")
    return value


def space_to_json(space: spaces.Space) -> dict[str, Any]:
    """
    A team space as plain JSON (the kinds the team VecEnv uses).

    :param space: a ``Dict``, ``Box``, ``MultiBinary``, ``MultiDiscrete`` or ``Discrete`` space
    :return: its description
    """
    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {key: space_to_json(value) for key, value in space.spaces.items()}}
    if isinstance(space, spaces.Box):
        return {"type": "Box", "low": space.low.tolist(), "high": space.high.tolist(), "dtype": str(space.dtype)}
    if isinstance(space, spaces.MultiBinary):
        return {"type": "MultiBinary", "n": np.asarray(space.n).tolist()}
    if isinstance(space, spaces.MultiDiscrete):
        return {"type": "MultiDiscrete", "nvec": space.nvec.tolist(), "dtype": str(space.dtype)}
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    raise TypeError(f"No plain description for a {type(space).__name__} space")


def space_from_json(description: dict[str, Any]) -> spaces.Space:
    """
    The space of :func:`space_to_json`.

    :param description: its description
    :return: the space
    """
    kind = description["type"]
    if kind == "Dict":
        return spaces.Dict({key: space_from_json(value) for key, value in description["spaces"].items()})
    if kind == "Box":
        dtype = np.dtype(description["dtype"])
        return spaces.Box(np.array(description["low"], dtype), np.array(description["high"], dtype), dtype=dtype)
    if kind == "MultiBinary":
        return spaces.MultiBinary(description["n"])
    if kind == "MultiDiscrete":
        return spaces.MultiDiscrete(np.array(description["nvec"]), dtype=np.dtype(description["dtype"]))
    if kind == "Discrete":
        return spaces.Discrete(description["n"], start=description["start"])
    raise ValueError(f"Unknown space type {kind!r} in the saved record")


def _plain_kwargs(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Keyword arguments with classes as ``{"class": name}`` (anything else must be JSON already)."""
    return {key: {"class": class_name(v)} if isinstance(v, type) else v for key, v in kwargs.items()}


def _kwargs_from_plain(kwargs: dict[str, Any], entry: str) -> dict[str, Any]:
    return {
        key: allowed_class(v["class"], entry) if isinstance(v, dict) and set(v) == {"class"} else v
        for key, v in kwargs.items()
    }


def plain_record(model: Any) -> dict[str, Any]:
    """
    Every attribute that SB3 would pickle into ``data``, as plain JSON, for a safe load.

    :param model: the EMIX model being saved
    :return: the record
    """
    record: dict[str, Any] = {
        "policy_class": class_name(model.policy_class),
        "replay_buffer_class": class_name(model.replay_buffer_class),
        "observation_space": space_to_json(model.observation_space),
        "action_space": space_to_json(model.action_space),
        "train_freq": [model.train_freq.frequency, model.train_freq.unit.value],
        "exploration_rng": model._exploration_rng.bit_generator.state,
        "policy_kwargs": _plain_kwargs(model.policy_kwargs),
        "replay_buffer_kwargs": _plain_kwargs(model.replay_buffer_kwargs),
    }
    # Episode statistics (deques of plain numbers) as lists.
    record["ep_info_buffer"] = [
        {k: float(v) for k, v in info.items() if isinstance(v, int | float | np.number)}
        for info in model.ep_info_buffer or []
    ]
    record["ep_success_buffer"] = [bool(s) for s in model.ep_success_buffer or []]
    return record


def _rebuilders(record: dict[str, Any], window: int) -> dict[str, Any]:
    """The saved attributes a safe load rebuilds from the record, by name."""
    generator = np.random.default_rng()
    generator.bit_generator.state = record["exploration_rng"]
    frequency, unit = record["train_freq"]
    return {
        "policy_class": allowed_class(record["policy_class"], "policy_class"),
        "replay_buffer_class": allowed_class(record["replay_buffer_class"], "replay_buffer_class"),
        "observation_space": space_from_json(record["observation_space"]),
        "action_space": space_from_json(record["action_space"]),
        "train_freq": TrainFreq(frequency, TrainFrequencyUnit(unit)),
        "_exploration_rng": generator,
        "policy_kwargs": _kwargs_from_plain(record["policy_kwargs"], "policy_kwargs"),
        "replay_buffer_kwargs": _kwargs_from_plain(record["replay_buffer_kwargs"], "replay_buffer_kwargs"),
        "ep_info_buffer": collections.deque(record["ep_info_buffer"], maxlen=window),
        "ep_success_buffer": collections.deque(record["ep_success_buffer"], maxlen=window),
    }


def safe_custom_objects(path: str | pathlib.Path | io.BufferedIOBase) -> dict[str, Any]:
    """
    ``custom_objects`` that replace every pickled entry of a saved model's ``data``, rebuilt from
    its plain record, so that SB3's load unpickles nothing. Refuses a file with a pickled entry
    the record cannot replace, naming it.

    :param path: the saved zip file
    :return: the replacements, for SB3's ``load``
    """
    source = path if isinstance(path, io.BufferedIOBase) else pathlib.Path(path)
    if not isinstance(source, io.BufferedIOBase) and not source.exists() and source.with_suffix(".zip").exists():
        source = source.with_suffix(".zip")
    try:
        with zipfile.ZipFile(source) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as error:
        raise ValueError(f"Could not read the saved model {path} ({type(error).__name__}: {error}).") from None
    finally:
        if isinstance(source, io.BufferedIOBase):
            source.seek(0)
    pickled = [key for key, value in data.items() if isinstance(value, dict) and ":serialized:" in value]
    record = data.get(RECORD)
    if not isinstance(record, dict):
        raise ValueError(
            f"{path} has no plain record of its pickled entries ({', '.join(pickled)}), so it cannot be loaded "
            "without unpickling them. It was saved by another program or an older sb3-emix: load it with "
            "safe=False only if you trust where it came from."
        )
    rebuilt = _rebuilders(record, int(data.get("_stats_window_size", 100)))
    # The schedule is rebuilt by _setup_model from learning_rate, which must then be a number.
    rebuilt["lr_schedule"] = None
    unknown = [key for key in pickled if key not in rebuilt]
    if unknown:
        raise ValueError(
            f"{path}: the entry {unknown[0]!r} of its data is a pickled Python object, which a safe load never "
            "unpickles (it could run code). Load it with safe=False only if you trust where it came from."
        )
    return {key: rebuilt[key] for key in pickled}
