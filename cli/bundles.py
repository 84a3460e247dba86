"""`sambar init`, `sambar inspect`, `sambar verify`: make, read and check bundles."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.panel import Panel
from rich.table import Table

from sambar_artifacts.bundle import Bundle, TaskCount, check_bundle_output, read_task_list
from sambar_artifacts.constants import DEFAULT_MAX_SHARD_BYTES
from sambar_artifacts.errors import BundleError, HubError
from sambar_artifacts.importance_file import load_importance
from sambar_artifacts.tensor_read import open_checkpoint

from ._common import console, examples, handle_errors, human_bytes, note, parse_size, read_json_object

app = typer.Typer()


def _read_json_arg(text: str | None, option: str) -> dict:
    return {} if text is None else read_json_object(text, option, "a JSON object or a JSON file", BundleError)


@app.command("init", epilog=examples("sambar init model.safetensors --importance omega.safetensors -o bundle", "sambar init ckpt-dir --tasks tasks.yaml --family mlp-gaussian -o bundle"))
@handle_errors
def init(
    checkpoint: Annotated[str, typer.Argument(metavar="CHECKPOINT", help="A .safetensors file, a directory with model.safetensors or a sharded index, or a Hub repo ORG/NAME[@REV].")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The bundle directory to write.")],
    importance: Annotated[Optional[Path], typer.Option(help="Ω̄ as a safetensors file keyed like the weights (float32).")] = None,
    tasks: Annotated[Optional[Path], typer.Option(help="Task list (JSON/YAML): [{name, instruction, role}] or {name: instruction}.")] = None,
    family: Annotated[str, typer.Option(help="Policy family: a built-in name or 'package.module:factory'.")] = "generic",
    config: Annotated[Optional[str], typer.Option(help="Policy config as JSON text or a JSON file (default: the checkpoint's config.json).")] = None,
    pretrain_tasks: Annotated[Optional[int], typer.Option(help="m, when more pretraining tasks were learned than the task list names.")] = None,
    provenance: Annotated[Optional[str], typer.Option(help="Importance provenance as JSON (default: from the importance file's metadata).")] = None,
    max_shard_size: Annotated[str, typer.Option(help="Shard weights above this size (e.g. 500MB).")] = f"{DEFAULT_MAX_SHARD_BYTES // 2**30}GiB",
    overwrite: Annotated[bool, typer.Option(help="Replace an existing bundle (atomically).")] = False,
) -> None:
    """Turn a safetensors checkpoint (+ importance, + task list) into a bundle."""
    from sambar_artifacts.atomic import output_lock  # the writers stay out of inspect's start-up

    with output_lock(out):  # before any work: a second writer to OUT is refused at once
        _init(checkpoint, out, importance, tasks, family, config, pretrain_tasks, provenance, max_shard_size, overwrite)


def _init(checkpoint, out, importance, tasks, family, config, pretrain_tasks, provenance, max_shard_size, overwrite) -> None:
    check_bundle_output(out, overwrite)
    source = None
    from sambar_artifacts import hub

    if hub.names_hub_repo(checkpoint):
        source = checkpoint
        try:
            checkpoint = hub.fetch_checkpoint(source)  # configs and safetensors only, at one commit
        except HubError as exc:
            raise BundleError(f"{source}: no such file or folder; as a Hub repo ORG/NAME: {exc}") from None
    else:
        checkpoint = Path(checkpoint)
        if not (checkpoint.exists() or checkpoint.is_symlink()):
            raise BundleError(f"{checkpoint}: no such file or folder")
    from sambar_artifacts.policies import lerobot as lerobot_family

    if family == "generic" and config is None:
        lerobot_family.refuse_incomplete_checkpoint(checkpoint)  # half a LeRobot folder is not a generic bundle
    weights = open_checkpoint(checkpoint)
    cfg = _read_json_arg(config, "--config")
    if family == "generic" and config is None and lerobot_family.looks_like_checkpoint(checkpoint):
        family = lerobot_family.FAMILY  # a LeRobot save_pretrained folder: keep its config and processors
    if family == lerobot_family.FAMILY:
        cfg = lerobot_family.checkpoint_policy_config(checkpoint, weights)
    elif config is None and checkpoint.is_dir() and (checkpoint / "config.json").is_file():
        cfg = _read_json_arg(str(checkpoint / "config.json"), "config.json")
    ledger = read_task_list(tasks) if tasks else []
    imp = None
    prov = _read_json_arg(provenance, "--provenance")
    if importance is not None:
        imp, file_prov = load_importance(importance)
        if provenance is None and file_prov is not None:
            prov = file_prov
    m = sum(t["role"] == "pretrain" for t in ledger)
    n = sum(t["role"] == "finetune" for t in ledger)
    if pretrain_tasks is not None:
        if pretrain_tasks < m:
            raise BundleError(f"--pretrain-tasks: {pretrain_tasks} is fewer than the {m} pretraining tasks in {tasks}")
        m = pretrain_tasks
    elif importance is not None and tasks is None:
        # No ledger: the count Ω̄ was written with is the only one there is. A count of 0 would
        # make the next finetune weight Ω̄ by nothing in eq. (11): the old tasks' importance lost.
        k = prov.get("task_count")
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise BundleError(f"--importance {importance}: does not record how many tasks Ω̄ averages; pass --tasks FILE (the tasks it covers) or --pretrain-tasks M")
        m = k
        note(f"Ω̄ averages {k} task(s), as {importance} records (unnamed: pass --tasks FILE to name them, --pretrain-tasks M to say another count)")
    # Ω̄ averages over every task the bundle has learned; a stale count would skew eq. (11).
    prov["task_count"] = m + n
    bundle = Bundle.create(
        weights,
        policy={"family": family, "config": cfg},
        importance=imp,
        provenance=prov,
        tasks=ledger,
        task_count=TaskCount(m, n),
        operation={"kind": "init", "params": {"checkpoint": source or str(checkpoint), "importance": str(importance) if importance else None}},
    )
    bundle.save(out, overwrite=overwrite, max_shard_bytes=parse_size(max_shard_size))
    console.print(f"[green]wrote[/] {out} ({bundle.content_id})", soft_wrap=True, highlight=False)


def _counts(b: Bundle, total: int) -> str:
    """Parameters and buffers (batch-norm statistics, …) apart where the bundle names its buffers."""
    names = ((b.policy.get("config") or {}).get("lerobot") or {}).get("buffers") if isinstance(b.policy.get("config"), dict) else None
    if not isinstance(names, list) or not b.has_weights:
        return f"{total:,} values (parameters and buffers)"
    infos = b.weights.infos()
    buffers = sum(infos[k].numel for k in names if k in infos)
    return f"{total - buffers:,} parameters + {buffers:,} in buffers"


@app.command("inspect", epilog=examples("sambar inspect faucet", "sambar inspect faucet --json"))
@handle_errors
def inspect(
    bundle: Annotated[Path, typer.Argument(help="Bundle directory.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Summarize a bundle: policy, tasks and counts, importance, sizes, lineage."""
    b = Bundle.load(bundle)
    s = b.summary()
    if as_json:
        typer.echo(json.dumps(s, indent=2))
        return
    tc = s["task_count"]
    head = Table.grid(padding=(0, 2))
    head.add_row("content id", s["content_id"])
    head.add_row("format", f"{s['spec_version']} (written by {s['tool']['name']} {s['tool']['version']}, {s['created_at']})")
    head.add_row("policy", f"{s['policy']['family']}, {_counts(b, s['policy']['num_parameters'])} {s['policy']['dtypes']}")
    head.add_row("tasks", f"m = {tc['pretrain']} pretraining, n = {tc['finetune']} finetuned")
    w = s["weights"]
    if w["ref"]:
        head.add_row("weights", f"pinned to {w['ref']['repo_id']}@{w['ref']['revision']} ({len(w['ref']['files'])} files)")
    else:
        head.add_row("weights", f"{len(w['files'])} file(s), {human_bytes(w['bytes'])}")
    imp = s["importance"]
    if imp:
        p = imp["provenance"]
        head.add_row(
            "importance",
            f"{human_bytes(imp['bytes'])}, {p['estimator']} per {p['granularity']}, over {p['task_count']} tasks"
            + (f", {p['num_batches']}×{p['batch_size']}" if p.get("num_batches") else ""),
        )
    else:
        head.add_row("importance", "none (finetune --method sambar needs one: sambar fisher / sambar pretrain)")
    op = s["lineage"]["operation"]
    parents = ", ".join(p["content_id"][:19] for p in s["lineage"]["parents"]) or "none"
    head.add_row("lineage", f"{op['kind']}{':' + op['method'] if op.get('method') else ''} from {parents}")
    if s["lineage"].get("source"):
        src = s["lineage"]["source"]
        head.add_row("source", f"{src['repo_id']}@{src.get('commit') or src.get('revision')}")
    head.add_row("evaluations", str(s["evaluations"]))
    head.add_row("integrity", "not verified: sizes and headers checked, hashes and values not read (run sambar verify)")
    console.print(Panel(head, title=escape(str(bundle)), expand=False))
    if s["tasks"]:
        t = Table(title="task ledger")
        for col in ("#", "name", "role", "method", "instruction"):
            t.add_column(col)
        for i, task in enumerate(s["tasks"], 1):
            t.add_row(str(i), task["name"], task["role"], task.get("method") or "", task["instruction"])
        console.print(t)


@app.command("verify", epilog=examples("sambar verify faucet", "sambar verify faucet --json"))
@handle_errors
def verify(
    bundle: Annotated[Path, typer.Argument(help="Bundle directory.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the problems as JSON.")] = False,
) -> None:
    """Check every file, hash and invariant of a bundle; exit 1 with a report if anything is wrong."""
    b = None
    try:
        b = Bundle.load(bundle, check=False)  # verify() reports every contradiction, not the first
        problems = b.verify()
    except BundleError as exc:
        problems = [str(exc)]
    if as_json:
        typer.echo(json.dumps({"bundle": str(bundle), "ok": not problems, "problems": problems,
                               "content_id": b.content_id if b is not None else None}, indent=2))
        if problems:
            raise typer.Exit(1)
        return
    if problems:
        console.print(f"[red]FAIL[/] {bundle}: {len(problems)} problem(s)", highlight=False, soft_wrap=True)
        for p in problems:
            console.print(f"  - {p}", highlight=False, soft_wrap=True)
        raise typer.Exit(1)
    console.print(f"[green]OK[/] {bundle}: {len(b.manifest.files)} files verified, {b.content_id}", highlight=False, soft_wrap=True)
