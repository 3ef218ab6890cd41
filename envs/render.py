"""An episode as an HTML page: Brax's three.js viewer, fed from MuJoCo's own kinematics.

Brax's viewer (`brax.io.html`) draws a `brax.System` from the body poses of each frame. An
episode recorded on the accelerator needs only its positions, `qpos` [T + 1, nq]
(`mbpo_jax.evaluation.record_episode`); the poses are computed here on the host by
`mujoco.mj_kinematics` on the environment's `MjModel`, which is exact and compiles nothing.

    html = envs.render.episode_html(env.mj_model, trajectory.qpos[: length + 1], env.dt)
"""

from __future__ import annotations

import copy
import warnings
from typing import NamedTuple

import mujoco
import numpy as np
from brax.base import Transform


class _Frame(NamedTuple):
    x: Transform  # all that `brax.io.json.dumps` reads of a state: the bodies' poses


def body_poses(mj_model: mujoco.MjModel, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World positions and orientations of every body but the world, frame by frame.

    Args:
        mj_model: the environment's model (`env.mj_model`).
        qpos: [T, nq] generalised positions.

    Returns:
        (pos [T, nbody - 1, 3], quat [T, nbody - 1, 4]), MuJoCo's `xpos` and `xquat` (w first).
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != mj_model.nq:
        raise ValueError(f"qpos must be [T, nq={mj_model.nq}], got {list(qpos.shape)}")
    if not np.all(np.isfinite(qpos)):
        raise ValueError("qpos holds non-finite values: there is no pose to draw")
    data = mujoco.MjData(mj_model)
    pos = np.empty((len(qpos), mj_model.nbody - 1, 3))
    quat = np.empty((len(qpos), mj_model.nbody - 1, 4))
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(mj_model, data)
        pos[t], quat[t] = data.xpos[1:], data.xquat[1:]
    return pos, quat


def episode_html(mj_model: mujoco.MjModel, qpos: np.ndarray, dt: float, height: int = 480) -> str:
    """An HTML page that replays the positions `qpos` [T, nq] in a browser, `dt` s apart.

    The model and the frames are embedded in the page; Brax's viewer script is loaded from the
    web when it is opened. `dt` is the environment's step (`env.dt`, `frame_skip` physics
    steps), which the viewer reads as the model's timestep.
    """
    from brax.io import html, mjcf

    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    pos, quat = body_poses(mj_model, qpos)
    timed = copy.copy(mj_model)
    timed.opt.timestep = dt
    with warnings.catch_warnings():
        # brax warns that its own pipelines are unmaintained; only its viewer is used here
        warnings.simplefilter("ignore", UserWarning)
        system = mjcf.load_model(timed)
    frames = [_Frame(Transform(pos=p, rot=q)) for p, q in zip(pos, quat, strict=True)]
    return html.render(system, frames, height=height)
