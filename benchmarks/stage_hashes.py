"""sha256 of the weights and importance of short training stages: refactors must keep them bit-identical.

Run before a change (``--write before.json``) and after it (``--check before.json``): every stage's
``weights.safetensors`` / ``importance.safetensors`` must hash the same, except where a fixed bug
changes them (say which, by name, with ``--expect-changed NAME``). Covers ``pretrain`` and
``finetune`` for sft, sambar, ewc, cotrain and lora, grad accumulation, and the torchrun paths
(DDP and FSDP2 on 1 and 2 gloo ranks, started as ``python -m sambar_cli`` with torchrun's
environment). CPU only, tiny models: about a minute.

    python benchmarks/stage_hashes.py --write /tmp/before.json
    python benchmarks/stage_hashes.py --check /tmp/before.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from sambar_artifacts.data import DemoSet, write_demos  # noqa: E402
from sambar_artifacts.finetune import TrainConfig, finetune, pretrain  # noqa: E402

FT = dict(steps=12, batch_size=9, lr=1e-2, fisher_batches=3, seed=3, log_every=4)
CLI_FT = ["--steps", "12", "--batch-size", "9", "--lr", "1e-2", "--fisher-batches", "3", "--seed", "3", "--no-progress"]


def _demos(tasks: dict[str, str], seed: int, episodes: int = 2, length: int = 12, obs_dim: int = 11, act_dim: int = 3) -> DemoSet:
    rng = np.random.default_rng(seed)
    obs, act, ep, ti = [], [], [], []
    for t, _ in enumerate(tasks):
        rule = rng.normal(size=(obs_dim, act_dim)).astype(np.float32) / np.sqrt(obs_dim)
        for _ in range(episodes):
            o = rng.normal(size=(length, obs_dim)).astype(np.float32)
            obs.append(o)
            act.append(np.tanh(o @ rule).astype(np.float32))
            ep.append(np.full(length, len(ep)))
            ti.append(np.full(length, t))
    return DemoSet(np.concatenate(obs), np.concatenate(act), np.concatenate(ep), np.concatenate(ti), list(tasks.values()), list(tasks))


def _hashes(bundle: Path) -> dict[str, str]:
    return {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted(bundle.glob("*.safetensors"))}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _torchrun(args: list[str], world: int) -> None:
    port = _free_port()
    procs = []
    for rank in range(world):
        env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank), "WORLD_SIZE": str(world),
               "LOCAL_RANK": str(rank), "LOCAL_WORLD_SIZE": str(world), "PYTHONPATH": str(ROOT)}
        procs.append(subprocess.Popen([sys.executable, "-m", "sambar_cli", *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outs = [p.communicate(timeout=600) for p in procs]
    if any(p.returncode for p in procs):
        raise SystemExit(f"torchrun {args}: " + " | ".join(o[1][-1500:] for o in outs))


def run(root: Path, distributed: bool = True) -> dict[str, dict[str, str]]:
    pre_demos = _demos({"a-v3": "do task a", "b-v3": "do task b"}, seed=0)
    new = _demos({"c-v3": "do task c"}, seed=7)
    write_demos(root / "new", list(new.episodes()))
    write_demos(root / "old", list(pre_demos.episodes()))
    out: dict[str, dict[str, str]] = {}
    pretrain(pre_demos, out=root / "pre", config=TrainConfig(steps=30, lr=1e-3, fisher_batches=2, batch_size=16, log_every=10), policy_config={"hidden": [16, 16]})
    out["pretrain"] = _hashes(root / "pre")
    stages = {
        "sft": ("sft", {}, {}),
        "sambar": ("sambar", {"rho": 0.5}, {}),
        "sambar-accum3": ("sambar", {"rho": 0.5}, {"grad_accum": 3}),
        "sambar-clip": ("sambar", {"rho": 0.5}, {"grad_clip": 0.5}),
        "ewc": ("ewc", {}, {}),
        "cotrain": ("cotrain", {}, {}),
        "lora": ("lora", {}, {}),
    }
    for name, (method, params, extra) in stages.items():
        finetune(root / "pre", root / "new", task="c-v3", out=root / name, method=method, method_params=params,
                 config=TrainConfig(**{**FT, **extra}), replay=root / "old" if method == "cotrain" else None)
        out[name] = _hashes(root / name)
    if distributed:
        for strategy in ("ddp", "fsdp"):
            for world, accum in ((1, 1), (2, 1), (2, 3)):
                name = f"{strategy}-w{world}-accum{accum}"
                _torchrun(["finetune", str(root / "pre"), "--data", str(root / "new"), "--task", "c-v3", "--out", str(root / name),
                           "--method", "sambar", "--rho", "0.5", *CLI_FT, "--grad-accum", str(accum), "--strategy", strategy], world)
                out[name] = _hashes(root / name)
        _report_closeness(root)
    return out


def _report_closeness(root: Path) -> None:
    """How close each torchrun stage is to the one-process stage it must equal (and to the one it must not)."""
    from sambar_artifacts.bundle import Bundle

    def rel(a: str, b: str) -> float:
        x, y = Bundle.load(root / a).state_dict(), Bundle.load(root / b).state_dict()
        return max(float((x[k].double() - y[k].double()).norm() / y[k].double().norm().clamp_min(1e-30)) for k in y)

    for strategy in ("ddp", "fsdp"):
        print(f"{strategy} 2 ranks: accum 1 vs one process accum 1 {rel(f'{strategy}-w2-accum1', 'sambar'):.1e}; "
              f"accum 3 vs one process accum 3 {rel(f'{strategy}-w2-accum3', 'sambar-accum3'):.1e}, "
              f"vs one process accum 1 {rel(f'{strategy}-w2-accum3', 'sambar'):.1e}", file=sys.stderr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", type=Path, help="write the hashes to this JSON file")
    ap.add_argument("--check", type=Path, help="compare with the hashes in this JSON file")
    ap.add_argument("--expect-changed", action="append", default=[], help="a stage whose hashes a fixed bug changes")
    ap.add_argument("--no-distributed", action="store_true", help="skip the torchrun stages")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        got = run(Path(tmp), distributed=not a.no_distributed)
    if a.write:
        a.write.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    if a.check:
        want = json.loads(a.check.read_text())
        bad = []
        for name, files in got.items():
            same = want.get(name) == files
            if name in a.expect_changed:
                print(f"{name}: {'UNCHANGED (expected a change)' if same else 'changed, as expected'}")
                bad += [name] if same else []
            elif name in want:
                print(f"{name}: {'identical' if same else 'DIFFERS'}")
                bad += [] if same else [name]
        raise SystemExit(1 if bad else 0)
    print(json.dumps(got, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
