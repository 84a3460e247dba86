"""Meta-World v3's task catalogue: names, instructions, task sets (no simulator import)."""

from __future__ import annotations

import difflib
from collections.abc import Sequence

from ...errors import SambarError

SUITE = "metaworld"
OBS_DIM = 39
ACT_DIM = 4
MAX_EPISODE_STEPS = 500

# One short instruction per Meta-World v3 task (all 50), used as LeRobot's "task" string and as
# the language input of instruction-conditioned policies. They must stay unique.
INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "pick up the ball and dunk it into the basket",
    "bin-picking-v3": "pick the puck out of the red bin and place it into the blue bin",
    "box-close-v3": "pick up the lid and place it on the box",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button from the top behind the wall",
    "button-press-v3": "press the button from the front",
    "button-press-wall-v3": "press the button from the front behind the wall",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "rotate the dial half a turn",
    "disassemble-v3": "pick the nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by turning the lock",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door by turning the lock",
    "hand-insert-v3": "insert the gripper into the hole",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "pull the drawer open",
    "faucet-open-v3": "turn the faucet handle to open it",
    "faucet-close-v3": "turn the faucet handle to close it",
    "hammer-v3": "hammer the nail into the wall",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "pick-out-of-hole-v3": "pick the peg out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "plate-slide-v3": "slide the plate into the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-back-v3": "slide the plate out of the cabinet",
    "plate-slide-back-side-v3": "slide the plate sideways out of the cabinet",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "unplug the peg from the side",
    "soccer-v3": "kick the ball into the goal",
    "stick-push-v3": "grasp the stick and push the box with it",
    "stick-pull-v3": "grasp the stick and pull the box with it",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck to the goal around the wall",
    "push-back-v3": "pull the puck back to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach the goal position over the wall",
    "shelf-place-v3": "pick up the puck and place it on the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-open-v3": "push the window open",
    "window-close-v3": "push the window closed",
}
TASKS: list[str] = list(INSTRUCTIONS)
# metaworld.env_dict.MT10_V3, in its order.
MT10: list[str] = [
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
]
TASK_SETS: dict[str, list[str]] = {"mt10": MT10, "mt50": TASKS, "all": TASKS}
_TASK_OF_INSTRUCTION = {v: k for k, v in INSTRUCTIONS.items()}



def resolve_tasks(spec: str | Sequence[str]) -> list[str]:
    """Resolve a task list: ``"mt10"``, ``"all"``/``"mt50"``, ``"a-v3,b-v3"`` or a list of names.

    Set names and task names may be mixed (``"mt10,hammer-v3"``); duplicates are dropped, order
    is kept.

    Raises:
        SambarError: An unknown name, listing the valid ones.
    """
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out: list[str] = []
    unknown: list[str] = []
    for raw in items:
        name = str(raw).strip()
        if not name:
            continue
        if name.lower() in TASK_SETS:
            out.extend(TASK_SETS[name.lower()])
        elif name in INSTRUCTIONS:
            out.append(name)
        else:
            unknown.append(name)
    if unknown:
        close = [m for u in unknown for m in difflib.get_close_matches(u, [*TASK_SETS, *TASKS], n=1, cutoff=0.6)]
        hint = f" (did you mean {', '.join(repr(c) for c in close)}?)" if close else ""
        raise SambarError(
            f"unknown Meta-World task(s) {', '.join(unknown)}{hint}; valid: {', '.join(TASK_SETS)} or "
            f"{', '.join(TASKS)}"
        )
    if not out:
        raise SambarError(f"empty Meta-World task list {spec!r}")
    return list(dict.fromkeys(out))


def instruction(task: str) -> str:
    """The language instruction of a task name."""
    resolve_tasks([task])
    return INSTRUCTIONS[task]


def task_of_instruction(text: str) -> str:
    """The task name of one of :data:`INSTRUCTIONS`' values."""
    try:
        return _TASK_OF_INSTRUCTION[text]
    except KeyError:
        raise SambarError(f"instruction {text!r} is not one of the Meta-World instructions") from None


def check_policy_dims(obs_dim: int, act_dim: int) -> str | None:
    """Return why a policy with these dims cannot run on Meta-World, or ``None`` if it can."""
    problems = []
    if obs_dim != OBS_DIM:
        problems.append(f"observation dim {obs_dim} != {OBS_DIM}")
    if act_dim != ACT_DIM:
        problems.append(f"action dim {act_dim} != {ACT_DIM}")
    if problems:
        return "policy does not fit Meta-World v3 (" + "; ".join(problems) + ")"
    return None


def require_policy_dims(obs_dim: int, act_dim: int) -> None:
    """Raise :class:`SambarError` with the reason if the dims do not fit Meta-World."""
    reason = check_policy_dims(obs_dim, act_dim)
    if reason:
        raise SambarError(reason)
