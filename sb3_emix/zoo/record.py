"""Watch a trained policy: greedy episodes rendered to GIF (and MP4 where imageio-ffmpeg is installed).

Frames come from the env's own ``render()`` in ``render_mode="rgb_array"``; imageio writes them
(Pillow for GIF, imageio-ffmpeg for MP4), as SB3's ``VecVideoRecorder`` leaves encoding to a library.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from sb3_emix.vec_env import as_team_vec_env


class RecordError(ValueError):
    """The env cannot give the frames a recording needs."""


class Recording(NamedTuple):
    """
    One recorded episode.

    :param paths: the files written (GIF, and MP4 where imageio-ffmpeg is installed)
    :param team_return: the episode's team return
    :param n_frames: frames written: one per step, each showing what the step's actions were taken on,
        captioned with the step and the return up to and including its reward (the last frame's
        is the episode's return, as in the file name)
    """

    paths: list[Path]
    team_return: float
    n_frames: int


def _frame(team_env: Any) -> np.ndarray:
    try:
        frame = team_env.get_images()[0]
    except Exception as error:  # pyglet without a display, a renderer that is not installed, ...
        raise RecordError(
            f"the env could not render a frame ({type(error).__name__}: {' '.join(str(error).split())[:200]}); "
            "envs that draw with pyglet (LBF, RWARE) need a display: run under xvfb-run"
        ) from error
    if not isinstance(frame, np.ndarray) or frame.ndim != 3:
        raise RecordError(
            f"the env's render() gave {type(frame).__name__}, not an rgb_array frame: build it with "
            "render_mode='rgb_array' (its metadata lists render_modes "
            f"{team_env.get_attr('metadata', indices=[0])[0].get('render_modes', [])})"
        )
    return frame


def _shown(team_return: float) -> str:
    """The return as the captions and the file names write it, so that the two always agree."""
    return f"{team_return:.2f}"


def _captioned(frame: np.ndarray, text: str) -> np.ndarray:
    """``frame`` with a caption strip on top (which also keeps two still frames apart: GIF writers merge equal ones)."""
    from PIL import Image, ImageDraw

    strip = np.full((18, frame.shape[1], 3), 255, dtype=np.uint8)
    image = Image.fromarray(np.concatenate([strip, frame[..., :3].astype(np.uint8)]))
    ImageDraw.Draw(image).text((4, 3), text, fill=(0, 0, 0))
    return np.asarray(image)


def record(
    model: Any, env: Any, path_stem: str | Path, n_episodes: int = 1, seed: int = 0, fps: int = 10
) -> list[Recording]:
    """
    Play ``n_episodes`` greedy episodes of ``model`` on ``env`` and write each as an animation.

    :param model: a trained :class:`~sb3_emix.EMIX`
    :param env: a PettingZoo ParallelEnv built with ``render_mode="rgb_array"`` (wrapped with the
        model's team settings), or a team VecEnv that draws (SMAX's)
    :param path_stem: files are written as ``<stem>_episode<i>_return<R>.gif`` (and ``.mp4``)
    :param n_episodes: episodes to record
    :param seed: seed of the env's first reset
    :param fps: frames per second of the animation
    :return: one :class:`Recording` per episode
    """
    import imageio.v3 as iio

    if getattr(env, "render_mode", None) != "rgb_array":
        modes = getattr(env, "metadata", {}).get("render_modes", [])
        raise RecordError(
            f"the env has render_mode={getattr(env, 'render_mode', None)!r}, and a recording needs 'rgb_array' "
            f"(its render_modes: {modes}); matrix games have nothing to draw"
        )
    team_env = as_team_vec_env(env, **model.team_settings)
    mp4 = importlib.util.find_spec("imageio_ffmpeg") is not None
    stem = Path(path_stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    recordings = []
    try:
        team_env.seed(seed)
        obs = team_env.reset()
        for episode in range(n_episodes):
            # Copy 0 is recorded (a team VecEnv such as SMAX's may step several).
            frames, total, state, start, done = [], 0.0, None, np.ones(team_env.num_envs, dtype=bool), False
            while not done:
                scene = _frame(team_env)
                actions, state = model.predict(obs, state, episode_start=start, deterministic=True)
                # At an episode end the VecEnv resets: obs is then the next episode's first, and
                # the terminal scene is gone, so the last frame is the scene of the last actions.
                obs, rewards, dones, _ = team_env.step(actions)
                total, done, start = total + float(rewards[0]), bool(dones[0]), dones
                # Captioned once the step's reward is in: the last frame shows the episode's return.
                frames.append(_captioned(scene, f"episode {episode}  step {len(frames)}  return {_shown(total)}"))
            name = f"{stem.name}_episode{episode}_return{_shown(total)}"
            paths = [stem.with_name(name + ".gif")]
            iio.imwrite(paths[0], np.stack(frames), extension=".gif", duration=int(1000 / fps), loop=0)
            if mp4:
                paths.append(stem.with_name(name + ".mp4"))
                iio.imwrite(paths[1], np.stack(frames), extension=".mp4", fps=fps)
            recordings.append(Recording(paths, total, len(frames)))
    finally:
        team_env.close()
    return recordings
