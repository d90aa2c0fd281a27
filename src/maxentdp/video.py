"""Videos of evaluation episodes: off-screen rendering (MuJoCo through EGL, OSMesa as the fallback) to MP4.

``maxentdp eval RUN_DIR --video out.mp4`` renders the evaluation episodes it scores and ``maxentdp train
--video-every K`` the first episode of every K-th evaluation (and of the last one), each frame with the
episode's running return burnt into its top-left corner. The rendered environment is a separate
``render_mode="rgb_array"`` instance whose physics is the evaluation's own: rendering reads the simulation
and changes nothing in it, and the evaluation's seeds and keys do not depend on it, so the measured
returns are those of a run without videos (``tests/test_video.py`` checks both).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from . import rundir
from .errors import ConfigError, RenderError

#: Off-screen back ends tried, in order, when MUJOCO_GL is not set.
BACKENDS = ("egl", "osmesa")
#: Frame size of the videos (a multiple of 16, which H.264 encoders want).
WIDTH = HEIGHT = 256

_chosen: str | None = None


def _probe(backend: str) -> str | None:
    """None when ``backend`` creates an OpenGL context here (tried in a child process, since a failed
    back end cannot be unloaded from this one), else the reason it failed."""
    code = f"import mujoco.{backend} as m; c = m.GLContext(16, 16); c.make_current(); c.free()"
    env = {**os.environ, "MUJOCO_GL": backend}
    env.setdefault("PYOPENGL_PLATFORM", backend if backend != "glfw" else "")
    if not env["PYOPENGL_PLATFORM"]:
        env.pop("PYOPENGL_PLATFORM")
    try:
        # close_fds=False lets subprocess start the child with posix_spawn instead of forking this (multithreaded,
        # JAX) process; Python opens its own files close-on-exec, so the child inherits nothing it should not.
        r = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120, close_fds=False
        )
    except (OSError, subprocess.SubprocessError) as e:
        return f"{type(e).__name__}: {e}"
    if r.returncode == 0:
        return None
    lines = [ln.strip() for ln in r.stderr.splitlines() if ln.strip()]
    return (lines[-1] if lines else f"exit status {r.returncode}")[:200]


def select_gl() -> str:
    """The OpenGL back end for MuJoCo's off-screen rendering: MUJOCO_GL when set, else the first of EGL and
    OSMesa that works (then exported as MUJOCO_GL). Raises :class:`RenderError` when none does."""
    global _chosen
    if _chosen is not None:
        return _chosen
    given = os.environ.get("MUJOCO_GL", "").strip().lower()
    tried = {}
    if given and given not in ("egl", "osmesa", "glfw"):
        tried[given] = "not a back end MuJoCo's Gymnasium renderer knows (egl, osmesa or glfw)"
    for b in [given] if given else list(BACKENDS):
        if b in tried:
            continue
        why = _probe(b)
        if why is None:
            os.environ["MUJOCO_GL"] = _chosen = b
            return b
        tried[b] = why
    reasons = "; ".join(f"MUJOCO_GL={b}: {why}" for b, why in tried.items())
    raise RenderError(
        f"Videos need off-screen OpenGL rendering, and no back end works on this machine ({reasons}). Install "
        "one: EGL, which uses the GPU driver's or Mesa's libEGL (Debian/Ubuntu: `apt-get install libegl1`), or "
        "OSMesa, software rendering without a GPU (`apt-get install libosmesa6`); then rerun, choosing it with "
        "MUJOCO_GL=egl or MUJOCO_GL=osmesa if you like (unset, maxentdp tries EGL, then OSMesa). Nothing was "
        "written."
    )


def check_output(path) -> Path:
    """The ``--video`` path: an .mp4 file that is not a directory (nothing is created yet)."""
    p = Path(path)
    if p.suffix.lower() != ".mp4":
        raise ConfigError(f"Invalid --video={str(path)!r}: videos are written as MP4. Give a path ending in .mp4.")
    if p.is_dir():
        raise ConfigError(f"Invalid --video={str(path)!r}: it is a directory. Give the path of an .mp4 file.")
    above = next((d for d in p.parents if d.exists()), None)
    if above is not None and not above.is_dir():
        raise ConfigError(
            f"Invalid --video={str(path)!r}: {above} is a file, so no video can be written below it. Give the "
            "path of an .mp4 file in a directory."
        )
    return p


def make_render_env(env_id: str, width: int = WIDTH, height: int = HEIGHT):
    """``envs.make_env`` with ``render_mode="rgb_array"``, checked by rendering one frame after a reset (the
    evaluation resets with its own seeds before every episode, so the check leaves no trace in it)."""
    from . import envs
    from .errors import EnvError

    try:  # before MuJoCo is first imported, which reads MUJOCO_GL
        select_gl()
        no_gl = None
    except RenderError as e:
        no_gl = e
    try:
        try:
            env = envs.make_env(env_id, render_mode="rgb_array", width=width, height=height)
        except EnvError:  # not a MuJoCo env: no width/height arguments
            env = envs.make_env(env_id, render_mode="rgb_array")
    except EnvError:
        if no_gl is not None:
            raise no_gl from None
        raise
    if no_gl is not None and envs.supports_state(env):  # MuJoCo renders through OpenGL
        env.close()
        raise no_gl
    try:
        env.reset(seed=0)
        frame = env.render()
    except Exception as e:
        env.close()
        raise RenderError(
            f"Environment {env_id!r} could not render a frame off-screen ({type(e).__name__}: "
            f"{e}). MuJoCo tasks render through EGL or OSMesa (set MUJOCO_GL=egl or osmesa); other "
            "environments need their own renderer (Gymnasium's classic-control tasks such as Pendulum-v1 "
            "render through pygame: `pip install 'maxentdp[classic]'`). Nothing was written."
        ) from None
    if not (isinstance(frame, np.ndarray) and frame.ndim == 3 and frame.shape[-1] == 3):
        env.close()
        raise RenderError(
            f"Environment {env_id!r} renders {type(frame).__name__} "
            f"{getattr(frame, 'shape', '')}, not an RGB array (H, W, 3); it cannot be recorded."
        )
    return env


def _font(height: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=max(10, height // 18))
    except TypeError:  # Pillow < 10.1: one bitmap size
        return ImageFont.load_default()


def stamp(frame: np.ndarray, text: str, font=None) -> np.ndarray:
    """``frame`` with ``text`` in white on a dark box in its top-left corner."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.ascontiguousarray(frame, dtype=np.uint8))
    draw = ImageDraw.Draw(img)
    font = font or _font(img.height)
    x0, y0, x1, y1 = draw.textbbox((4, 3), text, font=font)
    draw.rectangle((0, 0, x1 + 4, y1 + 4), fill=(0, 0, 0))
    draw.text((4, 3), text, fill=(255, 255, 255), font=font)
    return np.asarray(img)


class Recorder:
    """The ``on_frame`` hook of :func:`maxentdp.evaluation.evaluate`: renders the given episodes (None = all),
    each frame stamped with ``label``, the episode number and its running return."""

    def __init__(self, episodes=None, label: str = "", total: int | None = None):
        self.episodes = None if episodes is None else set(episodes)
        self.label, self.total = label, total
        self.frames: list[np.ndarray] = []
        self.returns: dict[int, float] = {}
        self.fps = 30
        self._font = None

    def __call__(self, env, episode: int, ret: float, length: int) -> None:
        if self.episodes is not None and episode not in self.episodes:
            return
        frame = env.render()
        if self._font is None:
            self._font = _font(frame.shape[0])
            self.fps = int(env.metadata.get("render_fps") or 30)
        of = f"/{self.total}" if self.total else ""
        self.frames.append(stamp(frame, f"{self.label}episode {episode + 1}{of}  return {ret:.1f}", self._font))
        self.returns[episode] = ret

    def write(self, path) -> Path:
        """Write the frames as an H.264 MP4 at the environment's frame rate (atomically: a temporary file
        renamed into place). Returns the path."""
        import imageio.v2 as imageio

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.part{os.getpid()}.mp4")
        try:
            with imageio.get_writer(
                tmp,
                format="FFMPEG",
                mode="I",
                fps=self.fps,
                codec="libx264",
                quality=7,
                macro_block_size=16,
                ffmpeg_log_level="error",
            ) as w:
                for f in self.frames:
                    w.append_data(f)
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
        return path


def due(t: int, steps: int, eval_every: int, video_every: int) -> bool:
    """Whether the evaluation at step ``t`` is recorded: every ``video_every``-th one, and the last."""
    return video_every > 0 and ((t // eval_every) % video_every == 0 and t % eval_every == 0 or t == steps)


def video_path(run_dir: Path, t: int) -> Path:
    return Path(run_dir) / rundir.VIDEOS_DIR / f"step_{t:09d}.mp4"
