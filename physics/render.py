"""Pictures of an executed plan with MuJoCo's offscreen renderer: a filmstrip PNG or an animated GIF.

Offscreen rendering needs an OpenGL context without a display: MUJOCO_GL=egl (Debian `libegl1`, with Mesa's
`libegl-mesa0` for software rendering) or MUJOCO_GL=osmesa (`libosmesa6`). The variable must be set before
`mujoco` is imported; `deploy.simulate` sets egl unless told otherwise. Without either, `RenderUnavailable` says
so and the physics result stands.
"""

from __future__ import annotations

import numpy as np


class RenderUnavailable(RuntimeError):
    """No OpenGL context for offscreen rendering (the message says what to install)."""


HOW_TO = ("offscreen rendering needs OpenGL: install libegl1 and libegl-mesa0 (MUJOCO_GL=egl, the default here) "
          "or libosmesa6 (MUJOCO_GL=osmesa), and set MUJOCO_GL before starting")


def frames(sim, trace: dict, times, width: int = 480, height: int = 360) -> list[np.ndarray]:
    """RGB frames (height, width, 3) of the executed run at the given times (s), from the trace's qpos."""
    import mujoco

    try:
        renderer = mujoco.Renderer(sim.model, height, width)
    except Exception as exc:  # noqa: BLE001 - any GL failure means no context
        raise RenderUnavailable(f"{HOW_TO} ({type(exc).__name__}: {exc})") from exc
    t = np.asarray(trace["t"], float)
    qpos = np.asarray(trace["qpos"], float)
    cam = mujoco.MjvCamera()
    cam.distance, cam.elevation, cam.azimuth = 0.6, -25.0, 135.0
    d = mujoco.MjData(sim.model)
    out = []
    try:
        for when in times:
            d.qpos[:] = qpos[int(np.clip(np.searchsorted(t, when), 0, len(t) - 1))]
            mujoco.mj_forward(sim.model, d)
            cam.lookat[:] = d.qpos[0:3]
            renderer.update_scene(d, camera=cam)
            out.append(renderer.render().copy())
    finally:
        renderer.close()
    return out


def filmstrip(sim, execution, path: str, n_frames: int = 6, title: str = "") -> None:
    """A PNG: n_frames snapshots along the run, and below them the planned and executed CoM paths (top view)
    and the CoM tracking error over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trace = execution.trace
    t = np.asarray(trace["t"], float)
    times = np.linspace(t[0], t[-1], n_frames)
    pics = frames(sim, trace, times)
    fig = plt.figure(figsize=(2.6 * n_frames, 5.6))
    grid = fig.add_gridspec(2, n_frames, height_ratios=[1.0, 0.9])
    for i, (img, when) in enumerate(zip(pics, times)):
        ax = fig.add_subplot(grid[0, i])
        ax.imshow(img)
        ax.set_title(f"t = {when:.2f} s", fontsize=9)
        ax.axis("off")
    com, plan = np.asarray(trace["com"]), np.asarray(trace["com_plan"])
    ax = fig.add_subplot(grid[1, : n_frames // 2])
    ax.plot(plan[:, 0], plan[:, 1], "k--", lw=1, label="planned CoM")
    ax.plot(com[:, 0], com[:, 1], "C0", lw=1.2, label="executed CoM")
    piles = sim.piles[sim.pile_index]
    lo, hi = plan[:, :2].min(axis=0) - 0.15, plan[:, :2].max(axis=0) + 0.15
    near = np.all((piles[:, :2] >= lo) & (piles[:, :2] <= hi), axis=1)
    ax.scatter(piles[near, 0], piles[near, 1], s=6, c="0.7", zorder=0, label="piles")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7)
    ax = fig.add_subplot(grid[1, n_frames // 2:])
    ax.plot(t, 1e3 * np.linalg.norm(com - plan, axis=1), "C3", lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("CoM error (mm)")
    fig.suptitle(title or f"{execution.outcome}: slip max {execution.slip_max_mm:.1f} mm, "
                          f"CoM rms {execution.com_rms_mm:.1f} mm", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def gif(sim, execution, path: str, fps: int = 20) -> None:
    """An animated GIF of the run at `fps` frames per simulated second (Pillow, which matplotlib brings)."""
    from PIL import Image

    t = np.asarray(execution.trace["t"], float)
    pics = frames(sim, execution.trace, np.arange(t[0], t[-1], 1.0 / fps), 320, 240)
    images = [Image.fromarray(p) for p in pics]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
