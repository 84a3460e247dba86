"""`sambar fisher`, `sambar finetune`: learn one new task into a bundle."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Optional

import typer

from sambar_artifacts.errors import SambarError
from sambar_artifacts.methods import METHODS

from ._common import StepProgress, console, handle_errors
from ._params import finetuning_sources, method_options

app = typer.Typer()

_METHOD_HELP = "One of: " + ", ".join(METHODS.names()) + " (`sambar methods` describes each)."
_STRATEGY_HELP = "none (one process), or under torchrun: ddp (replicated) or fsdp (FSDP2, sharded weights, optimizer and SAMBAR state)."
_PRECISION_HELP = "fp32, or bf16 (ddp: autocast; fsdp: MixedPrecisionPolicy); importance stays float32."


@app.command("fisher")
@handle_errors
def fisher(
    bundle: Annotated[Path, typer.Argument(help="Bundle whose policy the importance is for.")],
    data: Annotated[Path, typer.Option("--data", help="Demonstrations (LeRobotDataset v3 directory).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Where to write Ω (a float32 safetensors file).")],
    batches: Annotated[int, typer.Option("--batches", help="N_B, the number of minibatches.")] = 50,
    batch_size: Annotated[int, typer.Option(help="Minibatch size.")] = 64,
    granularity: Annotated[str, typer.Option(help="batch (Algorithm 1) or sample (eq. 10).")] = "batch",
    seed: Annotated[int, typer.Option(help="Seed of the minibatch draw.")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing output file.")] = False,
    strategy: Annotated[str, typer.Option(help=_STRATEGY_HELP)] = "none",
    precision: Annotated[str, typer.Option(help=_PRECISION_HELP)] = "fp32",
    trust_remote_code: Annotated[bool, typer.Option(help="Allow a policy family given as 'package.module:factory' that is not built in or installed (importing it runs its code).")] = False,
) -> None:
    """Compute the importance Ω (diagonal empirical Fisher) of a demo set for a bundle's policy."""
    from sambar_artifacts.finetune import TrainConfig, fisher as estimate_fisher
    from sambar_artifacts.importance_file import save_importance

    if out.exists() and not overwrite:
        raise SambarError(f"{out}: already exists (pass --overwrite to replace it)")
    cfg = TrainConfig(batch_size=batch_size, fisher_batches=batches, granularity=granularity, seed=seed)
    omega, prov = estimate_fisher(bundle, data, cfg, strategy=strategy, precision=precision, trust_remote_code=trust_remote_code)
    if not omega:  # a rank other than 0 of a distributed run: rank 0 writes
        return
    save_importance(out, omega, prov)
    total = sum(float(v.sum()) for v in omega.values())
    count = sum(v.numel() for v in omega.values())
    console.print(f"[green]wrote[/] {out}: Ω over {len(omega)} tensors, mean {total / max(count, 1):.3g} ({prov['granularity']}, {batches}×{prov['batch_size']})", highlight=False, soft_wrap=True)


@app.command("finetune")
@handle_errors
@method_options(finetuning_sources)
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
    fisher_batches: Annotated[int, typer.Option(help="N_B for the task importance Ωᵢ.")] = 50,
    granularity: Annotated[str, typer.Option(help="Importance granularity: batch or sample.")] = "batch",
    replay: Annotated[Optional[Path], typer.Option(help="cotrain: earlier tasks' demonstrations.")] = None,
    seed: Annotated[int, typer.Option(help="Seed (sampling, initialization).")] = 0,
    grad_clip: Annotated[Optional[float], typer.Option(help="Clip the gradient norm.")] = None,
    checkpoint_every: Annotated[int, typer.Option(help="Save a resumable checkpoint (OUT.ckpt) every N steps.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted run from OUT.ckpt.")] = False,
    allow_repeat: Annotated[bool, typer.Option(help="Learn a task already in the ledger again.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing output bundle.")] = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
    strategy: Annotated[str, typer.Option(help=_STRATEGY_HELP)] = "none",
    precision: Annotated[str, typer.Option(help=_PRECISION_HELP)] = "fp32",
    trust_remote_code: Annotated[bool, typer.Option(help="Allow a policy family given as 'package.module:factory' that is not built in or installed (importing it runs its code).")] = False,
    method_params: dict | None = None,
) -> None:
    """Learn one new task into a bundle: finetuned θ*, Ω̄ updated with eq. (11), task appended."""
    from sambar_artifacts.finetune import TrainConfig, finetune as run_finetune
    from sambar_artifacts.methods import get_method_class
    from sambar_artifacts.params import split_known

    # Keep only what this method declares: --rho means nothing to sft, and saying so beats ignoring it.
    params = split_known(method, get_method_class(method).params(), method_params or {})
    cfg = TrainConfig(
        steps=steps, batch_size=batch_size, lr=lr, weight_decay=weight_decay, seed=seed, grad_clip=grad_clip,
        fisher_batches=fisher_batches, granularity=granularity, checkpoint_every=checkpoint_every,
    )
    main = int(os.environ.get("RANK", "0")) == 0 or strategy == "none"
    with StepProgress(f"finetune {task} ({method})", steps, enabled=progress and main) as bar:
        child = run_finetune(
            bundle, data, task=task, out=out, instruction=instruction, method=method, method_params=params,
            config=cfg, replay=replay, allow_repeat=allow_repeat, overwrite=overwrite, resume=resume, progress=bar,
            strategy=strategy, precision=precision, trust_remote_code=trust_remote_code,
        )
    if child is None:  # a rank other than 0 of a distributed run: rank 0 wrote the bundle
        return
    tc = child.task_count
    console.print(f"[green]wrote[/] {out}: {tc.pretrain} + {tc.finetune} tasks ({child.content_id})", highlight=False, soft_wrap=True)


@app.command("methods")
@handle_errors
def methods(
    as_json: Annotated[bool, typer.Option("--json", help="Print machine-readable JSON.")] = False,
    markdown: Annotated[bool, typer.Option("--markdown", help="Print the Markdown table of docs/methods.md.")] = False,
) -> None:
    """List the finetuning methods, what each does, and its parameters with defaults and ranges."""
    from sambar_artifacts.methods import methods_markdown
    from sambar_artifacts.params import params_table

    if markdown:
        typer.echo(methods_markdown())
        return

    rows = []
    for name in METHODS.names():
        cls = METHODS.get(name)
        rows.append({"name": name, "description": cls.description, "needs_importance": cls.needs_importance,
                     "needs_replay": cls.needs_replay, "params": [dict(zip(("name", "default", "range", "help"), r)) for r in params_table(cls.params())]})
    if as_json:
        typer.echo(json.dumps(rows, indent=2, ensure_ascii=False))
        return
    for r in rows:
        needs = [w for w, flag in (("needs Ω̄", r["needs_importance"]), ("needs --replay", r["needs_replay"])) if flag]
        console.print(f"[bold]{r['name']}[/]  {r['description']}" + (f"  [dim]({', '.join(needs)})[/]" if needs else ""), highlight=False)
        for p in r["params"]:
            rng = f", {p['range']}" if p["range"] else ""
            console.print(f"    --{p['name'].replace('_', '-')} {p['default']}{rng}: {p['help']}", highlight=False)
