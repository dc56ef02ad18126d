"""Small helpers: atomic file replacement, interrupt-safe critical sections, glibc's malloc told to reuse memory."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import pathlib
import platform
import signal
import tempfile
import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

_deferring: list[bool] = []

# The random streams derived from one seed, each with an index of its own: the modules' initial
# weights (from the policy's base seed), exploration and replay sampling (from the model's seed).
RANDOM_STREAMS = (
    "agent",
    "agent_target",
    "mixer",
    "mixer_targets",
    "surprise_mixer",
    "exploration",
    "replay",
    "episodes",
)


def derived_seed(seed: int | None, stream: str, *keys: int) -> int:
    """
    A seed for one random stream, derived from ``seed`` (numpy's ``SeedSequence``), so that each
    stream draws the same numbers whatever the others draw.

    :param seed: the seed it derives from (``None``: fresh entropy)
    :param stream: one of :data:`RANDOM_STREAMS`
    :param keys: more integers it derives from (the ``episodes`` stream: the step count)
    :return: a 63-bit seed for ``torch.manual_seed`` or ``numpy.random.default_rng``
    """
    entropy = None if seed is None else [seed, RANDOM_STREAMS.index(stream), *keys]
    return int(np.random.SeedSequence(entropy).generate_state(1, np.uint64)[0] >> np.uint64(1))


# mallopt's parameters (glibc's malloc.h) and the values set: 32 MiB is the largest mmap threshold
# glibc accepts on 64-bit; 1 GiB of free heap is kept before any of it goes back to the OS.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD, _TRIM_THRESHOLD = 32 << 20, 1 << 30
_malloc_tuned: list[bool] = []


def reuse_freed_memory() -> bool:
    """
    Have glibc's malloc keep freed blocks of up to 32 MiB in the heap for reuse, instead of
    handing them back to the OS and taking fresh zeroed pages on the next allocation.

    A gradient step allocates and frees the same megabyte-sized tensors every time; with glibc's
    defaults each of them comes back as new, zeroed pages (the cost is in docs/performance.md,
    "Memory"). The price is that the process's resident memory stays at its
    peak. It is process-wide and lasts for the life of the process; :meth:`EMIX.learn` calls it
    on the CPU, and the learner process of ``overlap_learning`` at its start. Calls after the
    first do nothing. Settings the environment gives glibc's malloc win: with any ``MALLOC_*_``
    variable or a ``glibc.malloc`` tunable set (``MALLOC_MMAP_THRESHOLD_=131072`` keeps the
    memory of long-episode runs low, docs/performance.md) nothing is changed.

    :return: whether the setting is in force (``False`` where the C library is not glibc, or the
        environment sets malloc's behaviour)
    """
    if _malloc_tuned:
        return _malloc_tuned[0]
    applied = False
    user_set = any(name.startswith("MALLOC_") and name.endswith("_") for name in os.environ) or (
        "glibc.malloc" in os.environ.get("GLIBC_TUNABLES", "")
    )
    if not user_set and platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        # mallopt returns 1 on success; both must hold, or the trim alone would do nothing useful.
        applied = bool(libc.mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)) and bool(
            libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD)
        )
    _malloc_tuned.append(applied)
    return applied


@contextlib.contextmanager
def deferred_interrupt() -> Iterator[None]:
    """
    Hold back Ctrl-C (SIGINT) until the block has finished, then raise ``KeyboardInterrupt``.

    Used around updates that must happen whole (storing an episode, an optimizer step and its
    counters), so an interrupt never leaves them half done. Afterwards the handler in force
    before is back, and a held-back SIGINT goes to it: Python's default raises
    ``KeyboardInterrupt``, a custom handler is called, and an ignored SIGINT (a background job,
    ``nohup``) stays ignored. Outside the main thread signals cannot be handled, and the block
    runs unprotected.
    """
    if threading.current_thread() is not threading.main_thread() or _deferring:
        # Nested blocks are covered by the outermost one.
        yield
        return
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        # Nothing to hold back: an ignored SIGINT (a background job's) must not end the run after the block.
        yield
        return
    received: list[tuple[int, Any]] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: received.append((signum, frame)))
    _deferring.append(True)
    try:
        yield
    finally:
        _deferring.pop()
        signal.signal(signal.SIGINT, previous)
    if received:
        if callable(previous):
            # default_int_handler raises KeyboardInterrupt; a user's handler does what it does.
            previous(*received[0])
        else:
            # SIG_DFL, or a handler installed outside Python: the interrupt Python would raise.
            raise KeyboardInterrupt


def atomic_save(path: str | os.PathLike, write: Callable[[Any], None], suffix: str) -> pathlib.Path:
    """
    Write a file through ``write(file_object)`` into a temporary file beside ``path`` and rename
    it over ``path`` only once complete, so a crash or kill mid-write never destroys the
    previous file at ``path``.

    :param path: destination; ``suffix`` is appended when it has none (as SB3 does)
    :param write: writes the whole content to the binary file object it is given
    :param suffix: extension without the dot, e.g. ``"zip"`` or ``"pkl"``
    :return: the path written
    """
    target = pathlib.Path(path)
    if target.suffix == "":
        target = target.with_suffix(f".{suffix}")
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp_name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as file:
            write(file)
            file.flush()
            os.fsync(file.fileno())
        # mkstemp creates the file private (0600); give it the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_name, 0o666 & ~umask)
        os.replace(tmp_name, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise
    return target
