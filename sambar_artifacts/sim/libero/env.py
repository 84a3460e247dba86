"""One LIBERO task as a suite :class:`~sambar_artifacts.sim.base.Env`, observed as LeRobot observes it.

LeRobot's evaluation (``lerobot/envs/libero.py`` + ``LiberoProcessorStep``, v0.6.1) is followed
step for step, so a policy trained on LeRobot's LIBERO datasets sees what it saw in training:

* reset: ``env.seed``, ``env.reset()``, ``env.set_init_state(init_states[k])``, then 10 no-op
  steps (``[0, 0, 0, 0, 0, 0, -1]``) so objects settle; relative (delta) OSC control; hard
  resets (the scene is rebuilt) unless ``hard_reset=False``.
* observation: ``observation.images.image`` (agentview) and ``observation.images.image2``
  (wrist, ``robot0_eye_in_hand``), uint8 ``(H, W, 3)`` rotated by 180° (LeRobot flips both
  axes: the convention of its LIBERO datasets); ``observation.state`` float32 (8,) =
  end-effector position (3), its orientation as axis-angle (3), gripper joint positions (2).
* success: the env's own ``check_success()`` after each step; ``done`` is the env's.

Initial states: episode ``e`` of evaluation seed ``s`` starts from the task's fixed initial
state ``(s * 10 + e) mod n`` (LIBERO ships ``n = 50`` per task), so seeds 0–4 with 10 episodes
each are exactly LIBERO's 50-episode protocol, and 5 seeds × 5 episodes use 25 distinct states.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ...errors import SambarError
from . import backend, catalogue

IMAGE_KEY = "observation.images.image"
WRIST_KEY = "observation.images.image2"
STATE_KEY = "observation.state"
CAMERAS = {IMAGE_KEY: "agentview_image", WRIST_KEY: "robot0_eye_in_hand_image"}
STATE_DIM = 8
ACT_DIM = 7
IMAGE_SIZE = 256  # LeRobot's LIBERO datasets are 256x256
NOOP = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)
SETTLE_STEPS = 10  # LeRobot's num_steps_wait
EPISODES_PER_SEED = 10


def init_state_index(seed: int, episode: int, n_states: int) -> int:
    """Which fixed initial state episode ``episode`` of ``seed`` starts from."""
    if seed < 0 or episode < 0:
        raise SambarError(f"seed and episode must be >= 0, got seed={seed}, episode={episode}")
    return (seed * EPISODES_PER_SEED + episode) % n_states


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """Quaternion ``(x, y, z, w)`` → axis-angle (3,), as LeRobot's ``LiberoProcessorStep``."""
    q = np.asarray(quat, dtype=np.float32)
    w = float(np.clip(q[3], -1.0, 1.0))
    den = np.sqrt(max(1.0 - w * w, 0.0))
    if den <= 1e-10:
        return np.zeros(3, dtype=np.float32)
    return (q[:3] / den * (2.0 * np.arccos(w))).astype(np.float32)


def lerobot_observation(raw: dict[str, Any], render: bool) -> dict[str, np.ndarray]:
    """A raw LIBERO observation in LeRobot's feature names (after its env processor)."""
    state = np.concatenate([
        np.asarray(raw["robot0_eef_pos"], dtype=np.float32),
        quat2axisangle(raw["robot0_eef_quat"]),
        np.asarray(raw["robot0_gripper_qpos"], dtype=np.float32),
    ])
    obs = {STATE_KEY: state}
    if render:
        for key, cam in CAMERAS.items():
            obs[key] = np.ascontiguousarray(raw[cam][::-1, ::-1])
    return obs


class LiberoEnv:
    """A LIBERO task env in a worker process (see the module docs for what it observes).

    Args:
        task: LIBERO task name (see :mod:`.catalogue`).
        render: Render the two cameras (else state only: no GL context, much faster).
        image_size: Camera height and width.
        hard_reset: Rebuild the scene at every reset (LeRobot's default); False keeps it.
    """

    def __init__(self, task: str, *, render: bool = False, image_size: int = IMAGE_SIZE, hard_reset: bool = True):
        self.task = catalogue.resolve_tasks([task])[0]
        self.suite = catalogue.SUITE_OF[self.task]
        self.render = render
        _, _, envs = backend.modules()
        backend.check_assets()
        self.init_states = backend.init_states(self.suite, self.task)
        bddl = backend.bddl_file(self.suite, self.task)
        kwargs: dict[str, Any] = {"bddl_file_name": bddl, "hard_reset": hard_reset}
        if render:
            self.env = envs.OffScreenRenderEnv(camera_heights=image_size, camera_widths=image_size, **kwargs)
        else:
            self.env = envs.env_wrapper.ControlEnv(use_camera_obs=False, has_renderer=False, has_offscreen_renderer=False, **kwargs)
        self.init_index = -1

    def reset(self, seed: int, episode: int = 0) -> dict[str, np.ndarray]:
        self.init_index = init_state_index(seed, episode, len(self.init_states))
        self.env.seed(int(seed) * 100_003 + int(episode))
        self.env.reset()
        raw = self.env.set_init_state(self.init_states[self.init_index])
        for _ in range(SETTLE_STEPS):
            raw, _r, _done, _info = self.env.step(list(NOOP))
        for robot in self.env.env.robots:
            robot.controller.use_delta = True  # LeRobot's control_mode="relative"
        return lerobot_observation(raw, self.render)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool, bool]:
        raw, _r, done, _info = self.env.step(np.asarray(action, dtype=np.float64))
        return lerobot_observation(raw, self.render), bool(self.env.check_success()), bool(done)

    def check_success(self) -> bool:
        """The env's own success predicate on the current simulator state."""
        return bool(self.env.check_success())

    def observe(self) -> dict[str, np.ndarray]:
        """The current observation (after the caller changed the simulator state)."""
        self.env.env.sim.forward()
        return lerobot_observation(self.env.env._get_observations(force_update=True), self.render)

    def episode_info(self) -> dict[str, Any]:
        """The initial state the episode started from (``{"goal": [index]}``, like Meta-World's layout)."""
        return {"goal": [self.init_index]}

    def close(self) -> None:
        env = getattr(self, "env", None)
        if env is not None:
            try:
                env.close()
            finally:
                self.env = None
