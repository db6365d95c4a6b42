"""Off-screen rendering: the paper's Fig. 1 as one montage of the ten tasks, and episodes of a
policy as animations."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from lrlbench.envs.flat import FlatEnv
from lrlbench.envs.suite import Suite


class RenderError(RuntimeError):
    """An episode cannot be rendered or written: no OpenGL backend for off-screen rendering,
    an unsupported file suffix, or ffmpeg missing or failing (.mp4)."""


def render_task(suite: Suite, task_id: str, height: int = 240, width: int = 320) -> np.ndarray:
    """An RGB image of one task in its reset pose."""
    from lrlbench.envs import load

    env = load(task_id, seed=0, suite=suite)
    env.reset()
    return _render(env.physics, height, width)


def render_episode(env: FlatEnv, policy: Callable[[np.ndarray], np.ndarray],
                   height: int = 240, width: int = 320) -> tuple[list[np.ndarray], float, bool]:
    """The frames of one episode of `policy` on `env` (its reset pose first), its return and
    whether it succeeded."""
    obs, total, done = env.reset(), 0.0, False
    frames = [_render(env.env.physics, height, width)]
    while not done:
        obs, reward, done, _ = env.step(policy(obs))
        total += reward
        frames.append(_render(env.env.physics, height, width))
    return frames, total, env.success()


def write_animation(frames: list[np.ndarray], path: Path, fps: float) -> Path:
    """Frames as an animated GIF (Pillow) or an MP4 (ffmpeg, if on the PATH)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:],
                       duration=round(1000 / fps), loop=0)
        return path
    if path.suffix.lower() != ".mp4":
        raise RenderError(f"cannot write {path.name}: use a .gif or .mp4 file name")
    if shutil.which("ffmpeg") is None:
        raise RenderError("writing .mp4 needs ffmpeg on the PATH (e.g. apt-get install ffmpeg); "
                          "or write a .gif")
    height, width, _ = frames[0].shape
    proc = subprocess.run(["ffmpeg", "-loglevel", "error", "-y", "-f", "rawvideo",
                           "-pix_fmt", "rgb24", "-s", f"{width}x{height}", "-r", f"{fps:g}",
                           "-i", "-", "-pix_fmt", "yuv420p", str(path)],
                          input=np.stack(frames).tobytes(), capture_output=True, check=False)
    if proc.returncode:
        raise RenderError(f"ffmpeg could not write {path}: "
                          f"{proc.stderr.decode(errors='replace').strip()[:200]}")
    return path


def _render(physics: Any, height: int, width: int) -> np.ndarray:
    try:
        return physics.render(height=height, width=width, camera_id="oblique")
    except Exception as e:  # the GL error types differ between EGL, OSMesa and GLFW
        if "GL" in type(e).__name__ or "gl" in str(e).lower() or "render" in str(e).lower():
            raise RenderError(
                f"no OpenGL backend could render off-screen ({type(e).__name__}: {e}); "
                "set MUJOCO_GL to egl, osmesa or glfw and install its system library"
            ) from None
        raise


def montage(suite: Suite, out: Path, columns: int = 5) -> Path:
    """Render every task of the suite into one labelled image file."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(suite.tasks.values())
    rows = -(-len(tasks) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 2.6 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, task in zip(axes.ravel(), tasks, strict=False):
        ax.imshow(render_task(suite, task.id))
        ax.set_title(f"{task.id}: {task.shape}", fontsize=11)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
