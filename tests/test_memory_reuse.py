"""learn() on the CPU keeps the gradient step's freed memory for reuse (no fresh pages per step)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import textwrap

import pytest

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# In a fresh process, since the setting is process-wide: an earlier test's learn() would set it.
FAULTS_PER_STEP = textwrap.dedent(
    """
    import resource, warnings
    import torch as th
    th.set_num_threads(1)
    from sb3_emix import EMIX
    from sb3_emix.envs import simple_spread
    env = simple_spread(N=3, local_ratio=0.0, max_cycles=25, continuous_actions=False)
    model = EMIX("MlpPolicy", env, seed=0, device="cpu", learning_starts=10**9)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.learn(40 * 25)
    for _ in range(3):
        model.train(1, 32)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        model.train(1, 32)
    print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10)
    """
)


@pytest.mark.skipif(not GLIBC, reason="the setting is glibc's mallopt")
def test_gradient_steps_after_learn_take_no_fresh_pages():
    # With glibc's defaults EMIX's step on 32 simple_spread episodes took about 4,800 page faults
    # (its megabyte-sized temporaries came back as new pages each time); reused, about 10.
    out = subprocess.run([sys.executable, "-c", FAULTS_PER_STEP], capture_output=True, text=True, check=True)
    assert float(out.stdout.split()[-1]) < 500


@pytest.mark.skipif(not GLIBC, reason="the setting is glibc's mallopt")
def test_a_malloc_setting_in_the_environment_is_left_alone():
    # MALLOC_MMAP_THRESHOLD_=131072 is the documented way to keep long-episode runs' memory low.
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "131072"}
    code = "from sb3_emix.utils import reuse_freed_memory; print(reuse_freed_memory())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert out.stdout.split()[-1] == "False"
    plain = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert plain.stdout.split()[-1] == "True"
