"""envs/render.py: an episode's positions as Brax's HTML viewer, posed by MuJoCo's kinematics."""

import base64
import json
import re
import zlib

import mujoco
import numpy as np
import pytest

import envs
from envs import render


def _embedded(page: str) -> dict:
    # the page carries the system and its frames as zlib-compressed, base64-encoded JSON
    blob = max(re.findall(r'"([A-Za-z0-9+/=]{64,})"', page), key=len)
    return json.loads(zlib.decompress(base64.b64decode(blob)))


def test_body_poses_put_the_hopper_torso_where_its_slide_joints_say():
    m = envs.make("hopper").mj_model
    qpos = np.tile(m.qpos0, (3, 1))
    qpos[1, 0] += 0.7  # rootx slides the whole body forward
    qpos[2, 1] += 0.3  # rootz lifts it
    pos, quat = render.body_poses(m, qpos)
    assert pos.shape == (3, m.nbody - 1, 3) and quat.shape == (3, m.nbody - 1, 4)
    torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso") - 1
    np.testing.assert_allclose(pos[0, torso], [0.0, 0.0, 1.25], atol=1e-9)
    np.testing.assert_allclose(pos[1] - pos[0], np.tile([0.7, 0.0, 0.0], (m.nbody - 1, 1)))
    np.testing.assert_allclose(pos[2] - pos[0], np.tile([0.0, 0.0, 0.3], (m.nbody - 1, 1)))
    np.testing.assert_allclose(quat[:, torso], np.tile([1.0, 0, 0, 0], (3, 1)), atol=1e-12)
    with pytest.raises(ValueError, match=r"qpos must be \[T, nq=6\], got \[3, 5\]"):
        render.body_poses(m, qpos[:, :5])
    qpos[2, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        render.body_poses(m, qpos)


@pytest.mark.parametrize("name", ["hopper", "halfcheetah_flip", "ohob_cube"])
def test_episode_html_embeds_every_frame_at_the_environments_step(name):
    env = envs.make(name)
    m = env.mj_model
    rng = np.random.default_rng(0)
    qpos = m.qpos0 + 0.1 * rng.normal(size=(4, m.nq))
    page = render.episode_html(m, qpos, env.dt)
    system = _embedded(page)
    assert system["opt"]["timestep"] == pytest.approx(env.dt)
    assert m.opt.timestep < env.dt  # the caller's model is left as it was
    frames = system["states"]["x"]
    pos, quat = render.body_poses(m, qpos)
    assert len(frames) == 4
    for frame, p, q in zip(frames, pos, quat, strict=True):
        np.testing.assert_allclose(frame["pos"], p, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(frame["rot"], q, rtol=1e-6, atol=1e-9)
    assert sum(len(g) for g in system["geoms"].values()) == m.ngeom
    with pytest.raises(ValueError, match="dt must be positive"):
        render.episode_html(m, qpos, 0.0)
