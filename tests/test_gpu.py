"""device="cuda": rollouts and learner on the GPU (skipped without one)."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from conftest import toy_model
from toy_env import ToyEnv

from sb3_emix import EMIX

pytestmark = pytest.mark.skipif(not th.cuda.is_available(), reason="needs a CUDA GPU")


def test_cuda_training_keeps_networks_and_batches_on_the_gpu(tmp_path):
    model = toy_model(ToyEnv(masks=True), device="cuda", beta=0.1)
    model.learn(120)
    assert model._n_updates > 0
    assert all(p.is_cuda for p in model.policy.parameters())
    assert model._last_rnn_states[0].is_cuda
    batch = model.replay_buffer.sample(4)
    assert batch.obs.is_cuda and batch.action_mask.is_cuda
    model.save(tmp_path / "m.zip")
    cpu = EMIX.load(tmp_path / "m.zip", device="cpu")
    obs = model.env.reset()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], cpu.predict(obs, deterministic=True)[0])
