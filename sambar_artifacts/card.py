"""Model card (README.md) rendering for a bundle."""

from __future__ import annotations

from typing import Any


def render_card(manifest: dict[str, Any]) -> str:
    """Render the bundle's README.md from its manifest data.

    Args:
        manifest: The manifest JSON dict (``files`` and ``content_id`` may still be absent).
    """
    tasks = manifest.get("tasks", [])
    count = manifest.get("task_count", {})
    lines = [
        "---",
        "library_name: sambar-artifacts",
        "tags:\n- sambar\n- continual-learning\n- robotics",
        "---",
        "",
        f"# SAMBAR bundle ({manifest['policy']['family']})",
        "",
        f"Tasks learned: {count.get('pretrain', 0)} pretraining + {count.get('finetune', 0)} finetuned.",
        "",
    ]
    if tasks:
        lines += ["| # | task | role | instruction |", "| --- | --- | --- | --- |"]
        lines += [f"| {i} | {t['name']} | {t['role']} | {t['instruction']} |" for i, t in enumerate(tasks, 1)]
        lines.append("")
    lines += [
        "Continue finetuning without forgetting:",
        "",
        "```bash",
        "sambar finetune THIS_BUNDLE --data DEMOS --task NAME --instruction TEXT --method sambar --out NEW",
        "```",
        "",
    ]
    return "\n".join(lines)
