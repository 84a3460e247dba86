"""Fisher and SAMBAR steps of a LeRobot policy: throughput as ratios, measured in one run.

On CUDA (``--device cuda``): a ~100M-parameter ACT (dim_model 1024, 8 encoder / 4 decoder
layers, resnet18 backbone, 96×96 camera) in bf16 autocast. On the CPU (default, tested): a tiny
ACT. Prints and writes JSON with

* ``fisher_over_fwd_bwd``: one importance minibatch (``estimate_importance``, batch granularity,
  fp32 accumulators) over one plain forward+backward of the same batch;
* ``sambar_over_adamw``: one SAMBAR finetuning step (augment → AdamW → dual update) over one
  AdamW step (both with forward+backward).

Usage: ``python benchmarks/bench_gpu_lerobot.py [--device cuda] [--precision bf16] [--out FILE]``
(needs the lerobot extra; HF_HUB_OFFLINE=1, nothing is downloaded).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

from sambar_artifacts import hardware  # noqa: E402
from sambar_artifacts.importance import estimate_importance  # noqa: E402
from sambar_artifacts.sambar import Sambar  # noqa: E402


def make_act(big: bool, device: torch.device) -> tuple[torch.nn.Module, dict[str, torch.Tensor]]:
    """An ACT policy (random init, no pretrained backbone) and a training batch for it."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    size, chunk, batch = (96, 50, 16) if big else (32, 4, 4)
    dims = dict(dim_model=1024, n_heads=16, dim_feedforward=4096, n_encoder_layers=8, n_decoder_layers=4, n_vae_encoder_layers=4, latent_dim=32) if big else \
        dict(dim_model=16, n_heads=2, dim_feedforward=32, n_encoder_layers=1, n_decoder_layers=1, n_vae_encoder_layers=1, latent_dim=4)
    cfg = ACTConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (14,)), "observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, size, size))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (14,))},
        chunk_size=chunk, n_action_steps=chunk, pretrained_backbone_weights=None, device=str(device), **dims,
    )
    torch.manual_seed(0)
    policy = ACTPolicy(cfg).to(device).train()
    b = {
        "observation.state": torch.randn(batch, 14, device=device),
        "observation.images.top": torch.rand(batch, 3, size, size, device=device),
        "action": torch.randn(batch, chunk, 14, device=device),
        "action_is_pad": torch.zeros(batch, chunk, dtype=torch.bool, device=device),
    }
    return policy, b


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device: torch.device, repeats: int) -> float:
    """Median seconds of ``fn()`` over ``repeats`` calls after one warm-up."""
    fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    times.sort()
    return times[len(times) // 2]


def run(device: str = "cpu", precision: str = "fp32", repeats: int = 5, big: bool | None = None) -> dict:
    """Measure the two ratios; ``big`` defaults to True on CUDA."""
    dev = hardware.resolve_device(device)
    big = dev.type == "cuda" if big is None else big
    policy, batch = make_act(big, dev)
    loss_fn = hardware.with_autocast(lambda m, b: m.forward(dict(b))[0], dev, precision)
    params = [p for p in policy.parameters() if p.requires_grad]

    def fwd_bwd() -> None:
        policy.zero_grad(set_to_none=True)
        loss_fn(policy, batch).backward()

    def fisher() -> None:
        estimate_importance(policy, loss_fn, [batch])

    adamw = torch.optim.AdamW(params, lr=1e-5)

    def adamw_step() -> None:
        fwd_bwd()
        adamw.step()

    theta = {k: p.detach().clone() for k, p in policy.named_parameters() if p.requires_grad}
    omega = {k: torch.rand_like(v) for k, v in theta.items()}
    sambar = Sambar(policy, theta, omega, omega, rho=0.02)
    sopt = torch.optim.AdamW(params, lr=1e-5)

    def sambar_step() -> None:
        fwd_bwd()
        sambar.augment_gradients()
        sopt.step()
        sambar.dual_update()

    t_fb = timed(fwd_bwd, dev, repeats)
    t_fisher = timed(fisher, dev, repeats)
    t_adamw = timed(adamw_step, dev, repeats)
    t_sambar = timed(sambar_step, dev, repeats)
    return {
        "device": str(dev), "gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else None, "precision": precision,
        "policy": "act", "parameters": sum(p.numel() for p in policy.parameters()), "batch_size": len(batch["action"]),
        "seconds": {"fwd_bwd": t_fb, "fisher_batch": t_fisher, "adamw_step": t_adamw, "sambar_step": t_sambar},
        "fisher_over_fwd_bwd": t_fisher / t_fb, "sambar_over_adamw": t_sambar / t_adamw,
        "peak_memory_gib": torch.cuda.max_memory_allocated(dev) / 2**30 if dev.type == "cuda" else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", default=None, help="fp32 or bf16 (default: bf16 on CUDA, fp32 elsewhere)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    precision = a.precision or ("bf16" if a.device.startswith("cuda") else "fp32")
    res = run(a.device, precision, a.repeats)
    print(json.dumps(res, indent=2))
    if a.out:
        a.out.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
