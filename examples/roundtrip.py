"""A bundle round trip on generated weights: create, save, load lazily, verify, derive.

Run: python examples/roundtrip.py --out quickstart-out
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from sambar_artifacts.bundle import Bundle, TaskCount, task_entry


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("quickstart-out"))
    args = ap.parse_args()
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(39 + 64, 256), torch.nn.ReLU(), torch.nn.Linear(256, 8))
    weights = {k: v.detach() for k, v in model.state_dict().items()}
    importance = {k: torch.rand_like(v) * 1e-4 for k, v in weights.items()}
    bundle = Bundle.create(
        weights,
        policy={"family": "generic", "config": {"note": "random weights for a round trip"}},
        importance=importance,
        provenance={"granularity": "batch", "batch_size": 64, "num_batches": 50, "loss": "nll", "seed": 0},
        tasks=[task_entry("reach-v3", "reach the goal", "pretrain"), task_entry("push-v3", "push the puck to the goal", "pretrain")],
        task_count=TaskCount(2, 0),
    )
    path = bundle.save(args.out / "roundtrip-bundle", overwrite=True)
    loaded = Bundle.load(path)
    problems = loaded.verify()
    same = all(torch.equal(loaded.weights[k], v) for k, v in weights.items())
    print(f"saved {path} ({loaded.content_id})")
    print(f"tensors equal after round trip: {same}; verify problems: {problems or 'none'}")
    print(f"tasks: {loaded.task_count.pretrain} pretraining + {loaded.task_count.finetune} finetuned")
    if problems or not same:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
