"""LIBERO's task catalogue: the five standard suites, instructions, episode limits, name resolution.

Static, so task names resolve (and typos get suggestions) without a LIBERO backend installed.
A task is named by its LIBERO name (``KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it``,
``put_the_wine_bottle_on_the_rack``); all 130 names of the standard suites are distinct. A spec
may also use a suite name (``libero_goal``), ``libero_40`` (the four 10-task suites: the 40 tasks
of LeRobot's ``lerobot/libero`` dataset), ``SUITE:INDEX`` (LeRobot's ``task_id``), the paper's
short names (``pot-on-stove``), or a task's instruction text (what a LeRobot dataset stores as
its task).
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence

from ...errors import SambarError

# Generated from LIBERO's libero_suite_task_map.py (task_order_index 0: the order LeRobot's task_id counts in).
SUITE_TASKS: dict[str, tuple[str, ...]] = {
    "libero_spatial": (
        "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_cookie_box_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_next_to_the_cookie_box_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_next_to_the_plate_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_wooden_cabinet_and_place_it_on_the_plate",
    ),
    "libero_object": (
        "pick_up_the_alphabet_soup_and_place_it_in_the_basket",
        "pick_up_the_cream_cheese_and_place_it_in_the_basket",
        "pick_up_the_salad_dressing_and_place_it_in_the_basket",
        "pick_up_the_bbq_sauce_and_place_it_in_the_basket",
        "pick_up_the_ketchup_and_place_it_in_the_basket",
        "pick_up_the_tomato_sauce_and_place_it_in_the_basket",
        "pick_up_the_butter_and_place_it_in_the_basket",
        "pick_up_the_milk_and_place_it_in_the_basket",
        "pick_up_the_chocolate_pudding_and_place_it_in_the_basket",
        "pick_up_the_orange_juice_and_place_it_in_the_basket",
    ),
    "libero_goal": (
        "open_the_middle_drawer_of_the_cabinet",
        "put_the_bowl_on_the_stove",
        "put_the_wine_bottle_on_top_of_the_cabinet",
        "open_the_top_drawer_and_put_the_bowl_inside",
        "put_the_bowl_on_top_of_the_cabinet",
        "push_the_plate_to_the_front_of_the_stove",
        "put_the_cream_cheese_in_the_bowl",
        "turn_on_the_stove",
        "put_the_bowl_on_the_plate",
        "put_the_wine_bottle_on_the_rack",
    ),
    "libero_10": (
        "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
        "LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket",
        "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
        "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it",
        "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate",
        "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy",
        "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate",
        "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
        "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove",
        "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it",
    ),
    "libero_90": (
        "KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet",
        "KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet_and_put_the_black_bowl_on_top_of_it",
        "KITCHEN_SCENE10_put_the_black_bowl_in_the_top_drawer_of_the_cabinet",
        "KITCHEN_SCENE10_put_the_butter_at_the_back_in_the_top_drawer_of_the_cabinet_and_close_it",
        "KITCHEN_SCENE10_put_the_butter_at_the_front_in_the_top_drawer_of_the_cabinet_and_close_it",
        "KITCHEN_SCENE10_put_the_chocolate_pudding_in_the_top_drawer_of_the_cabinet_and_close_it",
        "KITCHEN_SCENE1_open_the_bottom_drawer_of_the_cabinet",
        "KITCHEN_SCENE1_open_the_top_drawer_of_the_cabinet",
        "KITCHEN_SCENE1_open_the_top_drawer_of_the_cabinet_and_put_the_bowl_in_it",
        "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate",
        "KITCHEN_SCENE1_put_the_black_bowl_on_top_of_the_cabinet",
        "KITCHEN_SCENE2_open_the_top_drawer_of_the_cabinet",
        "KITCHEN_SCENE2_put_the_black_bowl_at_the_back_on_the_plate",
        "KITCHEN_SCENE2_put_the_black_bowl_at_the_front_on_the_plate",
        "KITCHEN_SCENE2_put_the_middle_black_bowl_on_the_plate",
        "KITCHEN_SCENE2_put_the_middle_black_bowl_on_top_of_the_cabinet",
        "KITCHEN_SCENE2_stack_the_black_bowl_at_the_front_on_the_black_bowl_in_the_middle",
        "KITCHEN_SCENE2_stack_the_middle_black_bowl_on_the_back_black_bowl",
        "KITCHEN_SCENE3_put_the_frying_pan_on_the_stove",
        "KITCHEN_SCENE3_put_the_moka_pot_on_the_stove",
        "KITCHEN_SCENE3_turn_on_the_stove",
        "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_frying_pan_on_it",
        "KITCHEN_SCENE4_close_the_bottom_drawer_of_the_cabinet",
        "KITCHEN_SCENE4_close_the_bottom_drawer_of_the_cabinet_and_open_the_top_drawer",
        "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet",
        "KITCHEN_SCENE4_put_the_black_bowl_on_top_of_the_cabinet",
        "KITCHEN_SCENE4_put_the_wine_bottle_in_the_bottom_drawer_of_the_cabinet",
        "KITCHEN_SCENE4_put_the_wine_bottle_on_the_wine_rack",
        "KITCHEN_SCENE5_close_the_top_drawer_of_the_cabinet",
        "KITCHEN_SCENE5_put_the_black_bowl_in_the_top_drawer_of_the_cabinet",
        "KITCHEN_SCENE5_put_the_black_bowl_on_the_plate",
        "KITCHEN_SCENE5_put_the_black_bowl_on_top_of_the_cabinet",
        "KITCHEN_SCENE5_put_the_ketchup_in_the_top_drawer_of_the_cabinet",
        "KITCHEN_SCENE6_close_the_microwave",
        "KITCHEN_SCENE6_put_the_yellow_and_white_mug_to_the_front_of_the_white_mug",
        "KITCHEN_SCENE7_open_the_microwave",
        "KITCHEN_SCENE7_put_the_white_bowl_on_the_plate",
        "KITCHEN_SCENE7_put_the_white_bowl_to_the_right_of_the_plate",
        "KITCHEN_SCENE8_put_the_right_moka_pot_on_the_stove",
        "KITCHEN_SCENE8_turn_off_the_stove",
        "KITCHEN_SCENE9_put_the_frying_pan_on_the_cabinet_shelf",
        "KITCHEN_SCENE9_put_the_frying_pan_on_top_of_the_cabinet",
        "KITCHEN_SCENE9_put_the_frying_pan_under_the_cabinet_shelf",
        "KITCHEN_SCENE9_put_the_white_bowl_on_top_of_the_cabinet",
        "KITCHEN_SCENE9_turn_on_the_stove",
        "KITCHEN_SCENE9_turn_on_the_stove_and_put_the_frying_pan_on_it",
        "LIVING_ROOM_SCENE1_pick_up_the_alphabet_soup_and_put_it_in_the_basket",
        "LIVING_ROOM_SCENE1_pick_up_the_cream_cheese_box_and_put_it_in_the_basket",
        "LIVING_ROOM_SCENE1_pick_up_the_ketchup_and_put_it_in_the_basket",
        "LIVING_ROOM_SCENE1_pick_up_the_tomato_sauce_and_put_it_in_the_basket",
        "LIVING_ROOM_SCENE2_pick_up_the_alphabet_soup_and_put_it_in_the_basket",
        "LIVING_ROOM_SCENE2_pick_up_the_butter_and_put_it_in_the_basket",
        "LIVING_ROOM_SCENE2_pick_up_the_milk_and_put_it_in_the_basket",
        "LIVING_ROOM_SCENE2_pick_up_the_orange_juice_and_put_it_in_the_basket",
        "LIVING_ROOM_SCENE2_pick_up_the_tomato_sauce_and_put_it_in_the_basket",
        "LIVING_ROOM_SCENE3_pick_up_the_alphabet_soup_and_put_it_in_the_tray",
        "LIVING_ROOM_SCENE3_pick_up_the_butter_and_put_it_in_the_tray",
        "LIVING_ROOM_SCENE3_pick_up_the_cream_cheese_and_put_it_in_the_tray",
        "LIVING_ROOM_SCENE3_pick_up_the_ketchup_and_put_it_in_the_tray",
        "LIVING_ROOM_SCENE3_pick_up_the_tomato_sauce_and_put_it_in_the_tray",
        "LIVING_ROOM_SCENE4_pick_up_the_black_bowl_on_the_left_and_put_it_in_the_tray",
        "LIVING_ROOM_SCENE4_pick_up_the_chocolate_pudding_and_put_it_in_the_tray",
        "LIVING_ROOM_SCENE4_pick_up_the_salad_dressing_and_put_it_in_the_tray",
        "LIVING_ROOM_SCENE4_stack_the_left_bowl_on_the_right_bowl_and_place_them_in_the_tray",
        "LIVING_ROOM_SCENE4_stack_the_right_bowl_on_the_left_bowl_and_place_them_in_the_tray",
        "LIVING_ROOM_SCENE5_put_the_red_mug_on_the_left_plate",
        "LIVING_ROOM_SCENE5_put_the_red_mug_on_the_right_plate",
        "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate",
        "LIVING_ROOM_SCENE5_put_the_yellow_and_white_mug_on_the_right_plate",
        "LIVING_ROOM_SCENE6_put_the_chocolate_pudding_to_the_left_of_the_plate",
        "LIVING_ROOM_SCENE6_put_the_chocolate_pudding_to_the_right_of_the_plate",
        "LIVING_ROOM_SCENE6_put_the_red_mug_on_the_plate",
        "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate",
        "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_front_compartment_of_the_caddy",
        "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_left_compartment_of_the_caddy",
        "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_right_compartment_of_the_caddy",
        "STUDY_SCENE1_pick_up_the_yellow_and_white_mug_and_place_it_to_the_right_of_the_caddy",
        "STUDY_SCENE2_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy",
        "STUDY_SCENE2_pick_up_the_book_and_place_it_in_the_front_compartment_of_the_caddy",
        "STUDY_SCENE2_pick_up_the_book_and_place_it_in_the_left_compartment_of_the_caddy",
        "STUDY_SCENE2_pick_up_the_book_and_place_it_in_the_right_compartment_of_the_caddy",
        "STUDY_SCENE3_pick_up_the_book_and_place_it_in_the_front_compartment_of_the_caddy",
        "STUDY_SCENE3_pick_up_the_book_and_place_it_in_the_left_compartment_of_the_caddy",
        "STUDY_SCENE3_pick_up_the_book_and_place_it_in_the_right_compartment_of_the_caddy",
        "STUDY_SCENE3_pick_up_the_red_mug_and_place_it_to_the_right_of_the_caddy",
        "STUDY_SCENE3_pick_up_the_white_mug_and_place_it_to_the_right_of_the_caddy",
        "STUDY_SCENE4_pick_up_the_book_in_the_middle_and_place_it_on_the_cabinet_shelf",
        "STUDY_SCENE4_pick_up_the_book_on_the_left_and_place_it_on_top_of_the_shelf",
        "STUDY_SCENE4_pick_up_the_book_on_the_right_and_place_it_on_the_cabinet_shelf",
        "STUDY_SCENE4_pick_up_the_book_on_the_right_and_place_it_under_the_cabinet_shelf",
    ),
}

# LeRobot's episode limits (lerobot/envs/libero.py, TASK_SUITE_MAX_STEPS): longest demo + margin.
MAX_STEPS: dict[str, int] = {"libero_spatial": 280, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}

# The tasks named in the paper's Section VI (finetuning targets of its three settings).
PAPER_TASKS: dict[str, str] = {
    "pot-on-stove": "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
    "mugs-on-plates": "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate",
    "items-into-basket": "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
    "bowl-in-drawer": "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it",
    "bottle-on-rack": "put_the_wine_bottle_on_the_rack",
}

TASK_SETS: dict[str, tuple[str, ...]] = {
    **SUITE_TASKS,
    "libero_long": SUITE_TASKS["libero_10"],
    "libero_40": tuple(t for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10") for t in SUITE_TASKS[s]),
    "libero_130": tuple(t for ts in SUITE_TASKS.values() for t in ts),
}
_FINETUNE = tuple(PAPER_TASKS.values())
# The paper's settings (Section VI) as task sets, so `--sequence paper-sequential` works anywhere a
# task spec does. Its pretraining subsets are not listed in the paper ("117 tasks drawn from
# LIBERO-90 with Spatial, Object and Goal", "32 of the 40, 8 from each suite"): these take every
# task of those suites except the finetuning ones (see presets.PRETRAIN_NOTE).
PRESETS: dict[str, tuple[str, ...]] = {
    "paper-sequential": tuple(PAPER_TASKS[t] for t in ("pot-on-stove", "bowl-in-drawer", "bottle-on-rack")),
    "paper-broad-finetune": tuple(PAPER_TASKS[t] for t in ("pot-on-stove", "mugs-on-plates", "items-into-basket")),
    "paper-narrow-finetune": tuple(PAPER_TASKS[t] for t in ("pot-on-stove", "bowl-in-drawer")),
    "paper-broad": tuple(t for s in ("libero_90", "libero_spatial", "libero_object", "libero_goal") for t in SUITE_TASKS[s] if t not in _FINETUNE),
    "paper-narrow": tuple(t for t in TASK_SETS["libero_40"] if t not in _FINETUNE[:1] + _FINETUNE[3:]),  # minus pot, drawer, rack
}
TASK_SETS.update(PRESETS)
SUITE_OF: dict[str, str] = {t: s for s, ts in SUITE_TASKS.items() for t in ts}
TASKS: tuple[str, ...] = tuple(SUITE_OF)
DEFAULT_INIT_STATES = 50  # LIBERO ships 50 fixed initial states per task


def language(task: str) -> str:
    """The instruction LIBERO derives from a task name (``benchmark.grab_language_from_filename``)."""
    if task[0].isupper():  # LIBERO-100 names start with the scene: drop "KITCHEN_SCENE3_"
        at = task.find("SCENE")
        task = task[at + (8 if "SCENE10" in task else 7):]
    return " ".join(task.split("_"))


INSTRUCTIONS: dict[str, str] = {t: language(t) for t in TASKS}
_BY_INSTRUCTION: dict[str, list[str]] = {}
for _t, _text in INSTRUCTIONS.items():
    _BY_INSTRUCTION.setdefault(_text.lower(), []).append(_t)


def _one(name: str) -> list[str] | None:
    key = name.strip()
    if key.lower() in TASK_SETS:
        return list(TASK_SETS[key.lower()])
    if key in SUITE_OF:
        return [key]
    if key.lower() in PAPER_TASKS:
        return [PAPER_TASKS[key.lower()]]
    suite, sep, index = key.rpartition(":")
    if sep and suite.lower() in SUITE_TASKS and index.isdigit():
        tasks = SUITE_TASKS[suite.lower()]
        if int(index) >= len(tasks):
            raise SambarError(f"LIBERO task {key!r}: {suite} has task ids 0..{len(tasks) - 1}")
        return [tasks[int(index)]]
    hits = _BY_INSTRUCTION.get(" ".join(key.lower().split()))
    if hits:
        if len(hits) > 1:
            raise SambarError(f"LIBERO instruction {key!r} names several tasks ({', '.join(hits)}); use the task name")
        return hits
    return None


def resolve_tasks(spec: str | Sequence[str]) -> list[str]:
    """Task names from a spec: suite/set names, task names, ``SUITE:INDEX``, short names, instructions.

    A string is split on commas; set names and task names may be mixed, duplicates are dropped,
    order is kept.

    Raises:
        SambarError: An unknown name, with the closest known names.
    """
    items = spec.split(",") if isinstance(spec, str) else [str(s) for s in spec]
    out: list[str] = []
    unknown: list[str] = []
    for raw in items:
        if not raw.strip():
            continue
        got = _one(raw)
        if got is None:
            unknown.append(raw.strip())
        else:
            out.extend(got)
    if unknown:
        pool = [*TASK_SETS, *PAPER_TASKS, *TASKS]
        close = [m for u in unknown for m in difflib.get_close_matches(u, pool, n=2, cutoff=0.6)]
        hint = f"; did you mean {', '.join(repr(c) for c in dict.fromkeys(close))}?" if close else ""
        raise SambarError(
            f"unknown LIBERO task(s) {', '.join(repr(u) for u in unknown)}{hint} "
            f"(valid: {', '.join(TASK_SETS)}, {', '.join(PAPER_TASKS)}, SUITE:INDEX, or one of the {len(TASKS)} task names)"
        )
    if not out:
        raise SambarError(f"empty LIBERO task list {spec!r}")
    return list(dict.fromkeys(out))


def suite_of(task: str) -> str:
    """The standard suite a task belongs to (``libero_goal``, ...)."""
    return SUITE_OF[resolve_tasks([task])[0]]


def max_steps(task: str) -> int:
    """LeRobot's step limit for the task's suite (spatial/object 280, goal 300, libero_10 520, libero_90 400)."""
    return MAX_STEPS[suite_of(task)]


def instruction(task: str) -> str:
    """The task's language instruction."""
    return INSTRUCTIONS[resolve_tasks([task])[0]]
