"""Render a rollout of a run's trained actors to MP4 or GIF.

    python -m mbca_jax.views.render RUN_DIR --out rollout.mp4 [--seed-index 0] [--steps 300]
        [--width 480 --height 320] [--fps 20] [--camera track]

One env is rolled out with the final actors of seed `--seed-index` (deterministic: the
actors' means; local observations normalised as in mbca_jax.views.evaluate) by the MJX env under
jit + lax.scan; the physics states (qpos, qvel) of every step are then drawn on the host with
mujoco.Renderer on the env's MjModel, with the step, reward and running episode return written
on each frame. Frame t shows the state the agents acted in at step t; its caption counts the
reward of that action. Episodes auto-reset as in training ("ep 2" on the frames after).

Offscreen OpenGL: MUJOCO_GL is honoured when set; otherwise EGL is tried, then OSMesa (CPU).
If neither works the command exits with status 2 naming the packages to install (libegl1,
libosmesa6). From Python: `render_run(run_dir, "rollout.gif", steps=100)`.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from mbca_jax.envs.build import from_config
from mbca_jax.run import xla_flags
from mbca_jax.run.cache import enable_compile_cache
from mbca_jax.views.loading import OneLineParser, ViewError, check_out

__all__ = ["render_run", "open_renderer", "render_frames", "caption", "write_video", "main"]

_FORMATS = (".mp4", ".gif")
# Pure-Python modules that bind an OpenGL platform when imported (mujoco's GL context and
# renderer wrappers, PyOpenGL). Dropped from sys.modules to switch backend in-process.
_GL_MODULES = (
    "OpenGL",
    "mujoco.rendering.classic",
    "mujoco.egl",
    "mujoco.osmesa",
    "mujoco.glfw",
    "mujoco.gl_context",
    "mujoco.renderer",
)
_INSTALL_HINT = (
    "install an offscreen OpenGL library: libegl1 (EGL; GPU drivers or Mesa) or libosmesa6 "
    "(CPU), e.g. `apt-get install libosmesa6`"
)


# -- OpenGL backend ---------------------------------------------------------------------------
def _loaded_backend() -> str | None:
    mod = sys.modules.get("mujoco.rendering.classic.gl_context")
    return None if mod is None else getattr(mod, "_MUJOCO_GL", None)


def _renderer_class(backend: str) -> Any:
    """mujoco's Renderer class bound to `backend`: MUJOCO_GL (and PYOPENGL_PLATFORM) are set
    before mujoco's GL modules are (re)imported, since they read them at import time."""
    os.environ["MUJOCO_GL"] = backend
    if _loaded_backend() != backend:
        for name in list(sys.modules):
            if any(name == m or name.startswith(m + ".") for m in _GL_MODULES):
                del sys.modules[name]
        if backend in ("egl", "osmesa"):
            os.environ["PYOPENGL_PLATFORM"] = backend
    from mujoco.rendering.classic.renderer import Renderer

    return Renderer


def gl_candidates() -> list[str]:
    """The backends to try: the user's MUJOCO_GL if set, else EGL then OSMesa."""
    user = os.environ.get("MUJOCO_GL", "").strip().lower()
    return [user] if user else ["egl", "osmesa"]


def open_renderer(model: Any, height: int, width: int) -> tuple[Any, str]:
    """A mujoco.Renderer of `model` (H x W) and the MUJOCO_GL backend it uses. Raises
    ViewError naming what to install when no backend works."""
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
    user_set = bool(os.environ.get("MUJOCO_GL", "").strip())
    errors = []
    for backend in gl_candidates():
        try:
            return _renderer_class(backend)(model, height, width), backend
        except Exception as e:  # noqa: BLE001 - any failure means: try the next backend
            errors.append(f"{backend}: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
    if not user_set:
        os.environ.pop("MUJOCO_GL", None)
    tried = "; ".join(errors)
    if user_set:
        raise ViewError(
            f"MUJOCO_GL from your environment cannot render offscreen ({tried}); unset it to "
            f"try EGL then OSMesa, or {_INSTALL_HINT}"
        )
    raise ViewError(f"no OpenGL backend can render offscreen ({tried}); {_INSTALL_HINT}")


def make_camera(model: Any, camera: str | None) -> Any:
    """The camera argument of Renderer.update_scene: a model camera (name or index), or for
    "tracking" (default when the model has no camera named "track") a camera tracking body 1
    (the torso)."""
    import mujoco

    if camera is None:
        camera = (
            "track"
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "track") >= 0
            else "tracking"
        )
    if camera != "tracking":
        if camera.lstrip("-").isdigit():
            idx = int(camera)
        else:
            idx = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if not 0 <= idx < model.ncam:
            names = [
                mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)
            ]
            raise ViewError(f"--camera {camera}: the model's cameras are {names} (or 'tracking')")
        return idx
    cam = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(model, cam)
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = 1
    cam.distance = (
        3.5  # metres: both robots are about 1 m across (model.stat.extent counts the floor)
    )
    cam.elevation = -20.0
    cam.azimuth = 90.0
    return cam


def render_frames(
    renderer: Any, model: Any, qpos: np.ndarray, qvel: np.ndarray, camera: Any
) -> np.ndarray:
    """Frames (T, H, W, 3) uint8 of the physics states qpos (T, nq), qvel (T, nv)."""
    import mujoco

    data = mujoco.MjData(model)
    frames = []
    for qp, qv in zip(qpos, qvel, strict=True):
        data.qpos[:] = qp
        data.qvel[:] = qv
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera=camera)
        frames.append(renderer.render().copy())
    return np.stack(frames)


# -- captions and files -----------------------------------------------------------------------
def episode_returns(reward: np.ndarray, done: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Running return within each episode (T,) and the episode number (T,) from 1, for
    rewards (T,) and done flags (T,) (an episode ends at a done step)."""
    ret, ep = np.zeros(len(reward)), np.zeros(len(reward), int)
    total, k = 0.0, 1
    for t, (r, d) in enumerate(zip(reward, done, strict=True)):
        total += float(r)
        ret[t], ep[t] = total, k
        if d:
            total, k = 0.0, k + 1
    return ret, ep


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def caption(frame: np.ndarray, lines: Sequence[str]) -> np.ndarray:
    """`frame` (H, W, 3) with `lines` written top-left on a dark box."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    font = _font(max(8, img.height // 18))
    text = "\n".join(lines)
    box = draw.multiline_textbbox((3, 2), text, font=font)
    draw.rectangle((0, 0, box[2] + 3, box[3] + 3), fill=(0, 0, 0))
    draw.multiline_text((3, 2), text, fill=(255, 255, 255), font=font)
    return np.asarray(img)


def _even(frames: np.ndarray) -> np.ndarray:
    """Pads (T, H, W, 3) to even H and W (H.264's yuv420p needs them) by edge replication."""
    t, h, w, _ = frames.shape
    return np.pad(frames, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode="edge")


def write_video(path: str, frames: np.ndarray, fps: float) -> str:
    """Writes frames (T, H, W, 3) uint8 to an .mp4 (H.264 via imageio-ffmpeg) or a looping
    .gif at `fps`."""
    import imageio.v2 as imageio

    if path.lower().endswith(".gif"):
        from PIL import Image

        imgs = [Image.fromarray(f) for f in frames]
        imgs[0].save(
            path,
            save_all=True,
            append_images=imgs[1:],
            duration=max(20, round(1000 / fps)),
            loop=0,
            optimize=False,
            disposal=1,
        )
    else:
        # imageio-ffmpeg starts ffmpeg with fork+exec; JAX warns about any fork (harmless here).
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
            with imageio.get_writer(
                path, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=1, quality=7
            ) as w:
                for f in _even(frames):
                    w.append_data(f)
    return path


# -- the command ------------------------------------------------------------------------------
def _captioned(frames: Any, title: str | None, reward: Any, ret: Any, ep: Any) -> np.ndarray:
    """The frames (T, H, W, 3) with each step's caption: `title` (if any), the step and
    episode, the step's reward and the episode's return so far."""
    steps = len(frames)
    return np.stack(
        [
            caption(
                f,
                ([title] if title else [])
                + [
                    f"t {t + 1}/{steps}" + (f"  ep {ep[t]}" if ep[-1] > 1 else ""),
                    f"r {reward[t]:+.2f}  R {ret[t]:+.1f}",
                ],
            )
            for t, f in enumerate(frames)
        ]
    )


def _check_args(run_dir: str, out: str, width: int, height: int) -> None:
    """ViewError, before anything is loaded, for a run without final actors (a missing run
    named first), an `out` that cannot be written as a video, or too small a frame."""
    from mbca_jax.views import loading as runs

    if not os.path.isfile(os.path.join(run_dir, "actors.msgpack")):
        runs.read_config(run_dir)  # names a missing run first
        raise ViewError(f"{run_dir}: no actors.msgpack (is the run finished?)")
    check_out(out, _FORMATS)
    if width < 8 or height < 8:
        raise ViewError(f"--width/--height must be >= 8, got {width}x{height}")


def render_run(
    run_dir: str,
    out: str,
    *,
    seed_index: int = 0,
    steps: int | None = None,
    width: int = 480,
    height: int = 320,
    fps: float | None = None,
    camera: str | None = None,
    seed: int = 0,
) -> dict:
    """Renders a deterministic rollout of RUN_DIR's final actors (seed `seed_index`, env reset
    key `seed`) to `out` (.mp4 or .gif). Returns {out, frames, return, episodes, backend}, the
    return being that of the first episode (cut at `steps`)."""
    import jax

    from mbca_jax.views import evaluate
    from mbca_jax.views import loading as runs

    _check_args(run_dir, out, width, height)
    cfg, actor, obs_stats = evaluate.load_actors(run_dir)
    if not 0 <= seed_index < cfg.num_seeds:
        raise ViewError(f"--seed-index {seed_index}: the run has {cfg.num_seeds} seed(s)")
    env = from_config(cfg)
    steps = steps or env.episode_length
    if steps < 1:
        raise ViewError(f"--steps must be >= 1, got {steps}")
    model = env.mj_model
    cam = make_camera(model, camera)
    renderer, backend = open_renderer(model, height, width)  # fails fast, before compiling
    try:
        roll = runs.rollout(
            cfg,
            env,
            runs.seed_slice(actor, seed_index),
            runs.seed_slice(obs_stats, seed_index),
            steps,
            jax.random.PRNGKey(seed),
        )
        frames = render_frames(renderer, model, roll.qpos, roll.qvel, cam)
    finally:
        renderer.close()
    ret, ep = episode_returns(roll.reward, roll.done)
    title = f"{runs.run_label(cfg.to_json())}, seed {seed_index}" if height >= 160 else None
    frames = _captioned(frames, title, roll.reward, ret, ep)
    fps = fps or 1.0 / env.dt
    try:
        write_video(out, frames, fps)
    except OSError as e:
        raise ViewError(f"--out {out}: cannot write ({e})") from None
    first_end = int(np.argmax(roll.done)) if roll.done.any() else steps - 1
    return {
        "out": out,
        "frames": int(len(frames)),
        "return": float(ret[first_end]),
        "episode_steps": first_end + 1,
        "episodes": int(ep[-1]),
        "backend": backend,
        "fps": float(fps),
    }


def build_parser() -> OneLineParser:
    p = OneLineParser(
        prog="python -m mbca_jax.views.render",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="a finished run of python -m mbca_jax.train")
    p.add_argument("--out", required=True, help="video to write: .mp4 (H.264) or .gif")
    p.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds (default 0)")
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="steps (= frames) to roll out (default: the run's episode length)",
    )
    p.add_argument("--width", type=int, default=480, help="frame width in pixels (default 480)")
    p.add_argument("--height", type=int, default=320, help="frame height in pixels (default 320)")
    p.add_argument(
        "--fps", type=float, default=None, help="frames per second (default: real time, 1 / env dt)"
    )
    p.add_argument(
        "--camera",
        default=None,
        help="a camera of the model (name or index) or 'tracking' (follows the torso); "
        "default: the model's 'track' camera if it has one, else 'tracking'",
    )
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the env's reset (default 0)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    xla_flags.for_this_process()
    enable_compile_cache()
    p = build_parser()
    a = p.parse_args(argv)
    try:
        res = render_run(
            a.run_dir,
            a.out,
            seed_index=a.seed_index,
            steps=a.steps,
            width=a.width,
            height=a.height,
            fps=a.fps,
            camera=a.camera,
            seed=a.seed,
        )
    except ViewError as e:
        p.fail(e)
    ended = f"first episode: {res['episode_steps']} steps" + (
        f", {res['episodes']} episodes in all" if res["episodes"] > 1 else ""
    )
    print(
        f"wrote {res['out']}: {res['frames']} frames at {res['fps']:g} fps, return {res['return']:.2f} "
        f"({ended}; MUJOCO_GL={res['backend']})",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
