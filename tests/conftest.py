from __future__ import annotations

import os

import numpy as np
import torch as th
from toy_env import ToyEnv

from sb3_emix import EMIX
from sb3_emix.buffers import EpisodeBatch
from sb3_emix.envs import simple_spread
from sb3_emix.loss import gradient_step

# Rendering (sb3-emix record) without a screen: pygame draws offscreen.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
# Tiny networks on two cores: one thread is many times faster and keeps runs repeatable.
th.set_num_threads(1)


def spread_env(**kwargs):
    args = dict(N=3, local_ratio=0.0, max_cycles=25, continuous_actions=False)
    args.update(kwargs)
    return simple_spread(**args)


def toy_model(env: ToyEnv | None = None, **kwargs) -> EMIX:
    """A small EMIX on the toy env that trains from its fourth episode."""
    args = dict(learning_starts=4, batch_size=4, target_update_interval=5, seed=0, device="cpu")
    args.update(kwargs)
    return EMIX("MlpPolicy", env if env is not None else ToyEnv(), **args)


def train_on(model: EMIX, batch: EpisodeBatch) -> dict[str, float]:
    """One gradient step of ``model`` on ``batch``, counted as ``train()`` counts it."""
    return gradient_step(model.policy, batch, model._loss_settings(), model._n_updates, model._count_update)


def params(model: EMIX) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy().copy() for k, v in model.policy.state_dict().items()}
