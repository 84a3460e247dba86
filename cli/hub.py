"""`sambar push` and `sambar pull`: bundles to and from the Hugging Face Hub.

The token comes only from the standard places (``HF_TOKEN`` or ``hf auth login``); there is
deliberately no ``--token`` option, so a token never lands in shell history or process lists.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from sambar_artifacts import hub

from ._common import console, examples, handle_errors

app = typer.Typer()


@app.command("push", epilog=examples("sambar push faucet my-org/sambar-faucet --message 'faucet on top of mt10'", "sambar push faucet my-org/sambar-faucet --revision dev --tag v1"))
@handle_errors
def push(
    bundle: Annotated[Path, typer.Argument(help="The bundle directory to push.")],
    repo_id: Annotated[str, typer.Argument(metavar="ORG/NAME", help="The Hub model repo (created if missing).")],
    revision: Annotated[Optional[str], typer.Option("--revision", help="Branch to push to (created from main if missing).")] = None,
    private: Annotated[bool, typer.Option("--private", help="Create the repo private.")] = False,
    message: Annotated[Optional[str], typer.Option("--message", help="Commit message.")] = None,
    tag: Annotated[Optional[str], typer.Option("--tag", help="Also tag the commit (refused before committing if the tag exists).")] = None,
    local_paths: Annotated[bool, typer.Option("--local-paths", help="Publish local paths (demo directories, checkpoint, merge inputs) as they are; by default only their last component is pushed.")] = False,
) -> None:
    """Verify a bundle and push it to ORG/NAME as one commit (unchanged files are not re-uploaded)."""
    hub.check_repo_id(repo_id)
    info = hub.push_to_hub(bundle, repo_id, revision=revision, private=private, message=message, tag=tag, local_paths=local_paths)
    where = f"{repo_id}@{revision or 'main'}"
    console.print(f"pushed {bundle} to {where}: commit {info.oid}" + (f", tag {tag}" if tag else ""), highlight=False, soft_wrap=True)
    console.print(info.commit_url, highlight=False, soft_wrap=True)


@app.command("pull", epilog=examples("sambar pull my-org/sambar-faucet", "sambar pull my-org/sambar-faucet@v1 ./faucet-v1"))
@handle_errors
def pull(
    repo: Annotated[str, typer.Argument(metavar="ORG/NAME[@REVISION]", help="The Hub repo, optionally at a branch, tag or commit.")],
    directory: Annotated[Optional[Path], typer.Argument(metavar="DIR", help="Target directory (default: ./NAME); must be absent or empty.")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a non-empty DIR (atomically).")] = False,
) -> None:
    """Download a bundle, verify every file's size and sha256, and write it to DIR."""
    repo_id, revision = hub.parse_repo_ref(repo)
    target = directory if directory is not None else Path(repo_id.split("/")[1])
    bundle = hub.pull(repo_id, revision=revision, local_dir=target, overwrite=overwrite)
    src = bundle.lineage.get("source") or {}
    tc = bundle.task_count
    pinned = bundle.manifest.weights_ref
    extra = f"; weights pinned to {pinned['repo_id']}@{pinned['revision']} (from the Hub cache)" if pinned else ""
    console.print(
        f"pulled {repo_id}@{src.get('commit', '?')} into {target} ({tc.pretrain}+{tc.finetune} tasks, verified){extra}",
        highlight=False,
        soft_wrap=True,
    )
