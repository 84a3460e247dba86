"""`sambar fisher`, `sambar finetune`: learn one new task into a bundle."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from safetensors.torch import save

from sambar_artifacts.atomic import atomic_write_bytes

from sambar_artifacts.constants import PROVENANCE_METADATA_KEY
from sambar_artifacts.errors import SambarError
from sambar_artifacts.finetune import TrainConfig, fisher as estimate_fisher, finetune as run_finetune
from sambar_artifacts.methods import METHODS

from ._common import StepProgress, console, handle_errors

app = typer.Typer()

_METHOD_HELP = "; ".join(f"{name}: {cls.description}" for name, cls in METHODS.items())


@app.command("fisher")
@handle_errors
def fisher(
    bundle: Annotated[Path, typer.Argument(help="Bundle whose policy the importance is for.")],
    data: Annotated[Path, typer.Option("--data", help="Demonstrations (LeRobotDataset v3 directory).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Where to write Ω (a float32 safetensors file).")],
    batches: Annotated[int, typer.Option("--batches", help="N_B, the number of minibatches.")] = 50,
    batch_size: Annotated[int, typer.Option(help="Minibatch size.")] = 64,
    granularity: Annotated[str, typer.Option(help="batch (Algorithm 1) or sample (eq. 10).")] = "batch",
    estimator: Annotated[str, typer.Option(help="Importance estimator: empirical (Algorithm 1: demonstrated actions) or expected (actions sampled from the policy).")] = "empirical",
    seed: Annotated[int, typer.Option(help="Seed of the minibatch draw.")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing output file.")] = False,
) -> None:
    """Compute the importance Ω (diagonal empirical Fisher) of a demo set for a bundle's policy."""
    if out.exists() and not overwrite:
        raise SambarError(f"{out}: already exists (pass --overwrite to replace it)")
    cfg = TrainConfig(batch_size=batch_size, fisher_batches=batches, granularity=granularity, estimator=estimator, seed=seed)
    omega, prov = estimate_fisher(bundle, data, cfg)
    atomic_write_bytes(out, save(omega, metadata={"format": "pt", PROVENANCE_METADATA_KEY: json.dumps(prov)}))
    total = sum(float(v.sum()) for v in omega.values())
    count = sum(v.numel() for v in omega.values())
    console.print(f"[green]wrote[/] {out}: Ω over {len(omega)} tensors, mean {total / max(count, 1):.3g} ({prov['estimator']}, {prov['granularity']}, {batches}×{prov['batch_size']})", highlight=False, soft_wrap=True)


@app.command("finetune")
@handle_errors
def finetune(
    bundle: Annotated[Path, typer.Argument(help="The bundle to continue from (θ*, Ω̄, task count).")],
    data: Annotated[Path, typer.Option("--data", help="The new task's demonstrations (LeRobotDataset v3 directory).")],
    task: Annotated[str, typer.Option("--task", help="Name of the new task in the ledger.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The new bundle's directory.")],
    instruction: Annotated[Optional[str], typer.Option(help="The task's language instruction (default: the demo set's).")] = None,
    method: Annotated[str, typer.Option(help=_METHOD_HELP)] = "sambar",
    steps: Annotated[int, typer.Option(help="Optimizer steps K.")] = 3000,
    batch_size: Annotated[int, typer.Option(help="Minibatch size.")] = 64,
    lr: Annotated[float, typer.Option(help="AdamW learning rate.")] = 1e-4,
    weight_decay: Annotated[float, typer.Option(help="AdamW weight decay.")] = 0.0,
    rho: Annotated[float, typer.Option(help="sambar / sambar-uniform: penalty ρ and dual step.")] = 0.02,
    eps: Annotated[float, typer.Option(help="sambar: stabilizer ε.")] = 1e-8,
    lam: Annotated[float, typer.Option(help="l2 / ewc: penalty λ.")] = 0.02,
    ewc_fisher: Annotated[str, typer.Option(help="ewc: F from the bundle's Ω̄ ('prior') or the stage-start Fisher ('task').")] = "prior",
    alpha: Annotated[float, typer.Option(help="retain: interpolation α.")] = 0.9,
    fisher_batches: Annotated[int, typer.Option(help="N_B for the task importance Ωᵢ.")] = 50,
    granularity: Annotated[str, typer.Option(help="Importance granularity: batch or sample.")] = "batch",
    estimator: Annotated[str, typer.Option(help="Importance estimator: empirical (Algorithm 1: demonstrated actions) or expected (actions sampled from the policy).")] = "empirical",
    replay: Annotated[Optional[Path], typer.Option(help="cotrain: earlier tasks' demonstrations.")] = None,
    seed: Annotated[int, typer.Option(help="Seed (sampling, initialization).")] = 0,
    grad_clip: Annotated[Optional[float], typer.Option(help="Clip the gradient norm.")] = None,
    checkpoint_every: Annotated[int, typer.Option(help="Save a resumable checkpoint (OUT.ckpt) every N steps.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted run from OUT.ckpt.")] = False,
    allow_repeat: Annotated[bool, typer.Option(help="Learn a task already in the ledger again.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing output bundle.")] = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Learn one new task into a bundle: finetuned θ*, Ω̄ updated with eq. (11), task appended."""
    cfg = TrainConfig(
        steps=steps, batch_size=batch_size, lr=lr, weight_decay=weight_decay, seed=seed, grad_clip=grad_clip,
        fisher_batches=fisher_batches, granularity=granularity, estimator=estimator, checkpoint_every=checkpoint_every,
    )
    params = {"rho": rho, "eps": eps, "lam": lam, "fisher": ewc_fisher, "alpha": alpha}
    with StepProgress(f"finetune {task} ({method})", steps, enabled=progress) as bar:
        child = run_finetune(
            bundle, data, task=task, out=out, instruction=instruction, method=method, method_params=params,
            config=cfg, replay=replay, allow_repeat=allow_repeat, overwrite=overwrite, resume=resume, progress=bar,
        )
    tc = child.task_count
    console.print(f"[green]wrote[/] {out}: {tc.pretrain} + {tc.finetune} tasks ({child.content_id})", highlight=False, soft_wrap=True)
