"""LIBERO as a :class:`~sambar_artifacts.sim.base.Suite` (the built-in ``libero``)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

from ...errors import SambarError
from ...policies.base import ACTION, OBS_STATE, FeatureType, PolicyFeature
from ..base import Env, Expert, Suite
from . import backend, catalogue
from .env import ACT_DIM, CAMERAS, IMAGE_SIZE, STATE_DIM, LiberoEnv

RENDER_HINT = (
    "rendering LIBERO cameras needs MuJoCo offscreen OpenGL: MUJOCO_GL=egl (a GPU, or Mesa's software EGL) "
    "or MUJOCO_GL=osmesa (libosmesa6)"
)


def _env(key: str, default: Any) -> str:
    value = os.environ.get(f"SAMBAR_LIBERO_{key}", "").strip()
    if value and key != "HARD_RESET" and not value.isdigit():
        raise SambarError(f"SAMBAR_LIBERO_{key}={value!r}: expected a positive integer")
    return value or str(default)


class LiberoSuite(Suite):
    """The 130 tasks of LIBERO's five standard suites, observed as LeRobot's LIBERO env wrapper does.

    No scripted experts: demonstrations come from a LeRobot LIBERO dataset.

    Args:
        image_size: Camera height and width (default 256: LeRobot's LIBERO datasets;
            ``$SAMBAR_LIBERO_IMAGE_SIZE``).
        hard_reset: Rebuild the scene at each reset, as LeRobot does (default True;
            ``$SAMBAR_LIBERO_HARD_RESET=0`` keeps it, several times faster on a CPU).
        max_steps: Cap every episode at this many steps (default: LeRobot's limit per suite;
            ``$SAMBAR_LIBERO_MAX_STEPS``, for smoke runs).
    """

    name = "libero"
    preload = ("sambar_artifacts.sim.libero.suite", "sambar_artifacts.sim.libero.backend")

    def __init__(self, image_size: int | None = None, hard_reset: bool | None = None, max_steps: int | None = None):
        # Defaults may come from the environment (SAMBAR_LIBERO_IMAGE_SIZE, _HARD_RESET, _MAX_STEPS):
        # the CLI's `--suite libero` builds the suite by name, and smoke runs want small settings.
        image_size = int(_env("IMAGE_SIZE", IMAGE_SIZE)) if image_size is None else image_size
        hard_reset = _env("HARD_RESET", "1") not in ("0", "false", "no") if hard_reset is None else hard_reset
        if max_steps is None and _env("MAX_STEPS", ""):
            max_steps = int(_env("MAX_STEPS", ""))
        if image_size < 8:
            raise SambarError(f"image_size must be >= 8, got {image_size}")
        if max_steps is not None and max_steps < 1:
            raise SambarError(f"max_steps must be >= 1, got {max_steps}")
        self.image_size = int(image_size)
        self.hard_reset = bool(hard_reset)
        self.step_cap = max_steps

    def __reduce__(self) -> Any:  # workers rebuild it with the same settings
        return (LiberoSuite, (self.image_size, self.hard_reset, self.step_cap))

    def features(self, render: bool = False) -> dict[str, PolicyFeature]:
        out = {OBS_STATE: PolicyFeature(FeatureType.STATE, (STATE_DIM,))}
        if render:
            for key in CAMERAS:
                out[key] = PolicyFeature(FeatureType.VISUAL, (3, self.image_size, self.image_size))
        out[ACTION] = PolicyFeature(FeatureType.ACTION, (ACT_DIM,))
        return out

    def resolve_tasks(self, spec: str | Sequence[str]) -> list[str]:
        return catalogue.resolve_tasks(spec)

    def instruction(self, task: str) -> str:
        return catalogue.instruction(task)

    def max_steps(self, task: str) -> int:
        limit = catalogue.max_steps(task)
        return limit if self.step_cap is None else min(limit, self.step_cap)

    def make_env(self, task: str, *, render: bool = False, stream: str = "eval") -> Env:
        if stream != "eval":
            raise SambarError(f"LIBERO has only its fixed evaluation initial states (stream 'eval'), not {stream!r}")
        return LiberoEnv(task, render=render, image_size=self.image_size, hard_reset=self.hard_reset)

    def expert(self, task: str) -> Expert | None:
        return None  # LIBERO has no scripted experts

    def available(self, render: bool = False) -> None:
        backend.modules()
        backend.check_assets()
        if render:
            check_rendering()

    def record_info(self) -> dict[str, Any]:
        """What to write into evaluation records: the backend that ran and its versions."""
        return {**backend.describe(), "image_size": self.image_size, "hard_reset": self.hard_reset, "max_steps": self.step_cap}


def check_rendering() -> None:
    """Raise with :data:`RENDER_HINT` when MuJoCo cannot render offscreen in this process."""
    backend.modules()  # sets MUJOCO_GL before mujoco's GL is first used
    try:
        import mujoco

        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom type='sphere' size='.1'/></worldbody></mujoco>")
        with mujoco.Renderer(model, 8, 8) as r:
            r.update_scene(mujoco.MjData(model))
            r.render()
    except Exception as exc:  # GL backends fail in many ways
        raise SambarError(f"{RENDER_HINT}; it failed here ({type(exc).__name__}: {str(exc)[:120] or 'no message'})") from None
