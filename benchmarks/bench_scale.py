"""Scale benchmark: every bundle command on a pi0.5-shaped checkpoint, against a copy of the same bytes.

Builds a synthetic checkpoint shaped like pi0.5 (PaliGemma: a Gemma 2B language model with its
257k-token embedding and a SigLIP vision tower; a Gemma 300M action expert; the action and time
projections), every width scaled by one factor so that the parameter count is ``--params``
(layer counts kept). Weights are float32 (or ``--dtype bf16``), Ω̄ float32, deterministic
pseudo-random values. The weights are sharded as LeRobot / Hugging Face exports are:
``model-0000i-of-0000N.safetensors`` + ``model.safetensors.index.json`` (3 shards).

Each command runs as the real CLI (``python -m sambar_cli``) in a fresh process:

- ``init``      -- from the sharded folder, with ``--importance`` and ``--tasks``: bundle A;
- ``inspect``, ``verify`` of A;
- ``merge -m linear``, ``-m fisher`` of A and B, ``-m ties`` of A and B with ``--base`` P
  (B and P are made with ``Bundle.create``, the same shapes, other seeds);
- ``export``    -- of E, A's weights under a ``lerobot`` policy config (export only writes that
  family; lerobot itself is not needed to write the folder);
- ``push`` of A to the project's local Hub server (``tests/hubserver.py``, in this process),
  ``pull`` of it into a new directory, and a ``pull`` killed (SIGKILL) while the largest file is
  half downloaded (the server holds the body there), then run again, and ``verify`` of what it
  wrote. (The rerun's ranged requests and the partial files left in the Hub cache are counted:
  ``sambar pull`` resumes its own ``<sha256>.sambar-partial``; huggingface_hub 2.x alone would
  start again and leave its process-unique ``.incomplete`` file behind.)

Just before each command the same process tree runs its copy: ``cp -r`` of the bytes the command
reads and writes, then ``sync`` of every copied file (the commands fsync what they write); for
``inspect`` and ``verify``, which write nothing, ``cat`` of the bundle's files to /dev/null (the
resumed pull's copy runs before the killed pull, while the cache is empty, so that the disk holds
three bundles at most). A command's wall time is divided by that copy's, so a burst of load from other jobs on a shared
machine hits both. Per command:

- × copy: wall ÷ the copy's wall, measured just before it;
- CPU ÷ copy's: the same for CPU seconds, which the scheduler does not inflate;
- CPU s/GB: user + system seconds of the process tree (``RUSAGE_CHILDREN``) ÷ the GB of tensor
  files the command handles (the bundle's, the output's for merge/export); the server's CPU for
  push and pull is not counted (it runs in this process);
- peak anon ÷ largest: the largest sum of ``RssAnon`` over the process tree (sampled from /proc
  every 20 ms; file pages, mapped or cached, are not anonymous), minus ``sambar --version``'s,
  ÷ the largest tensor's bytes. The ``--version`` peak and the largest tensor are reported.

    python benchmarks/bench_scale.py --params 1e8            # prints the table
    python benchmarks/bench_scale.py --quick                 # ~2M parameters, seconds
    python benchmarks/bench_scale.py --params 1e9 --json out/scale-1e9.json
    python benchmarks/bench_scale.py --params 3.6e9 --skip merges,hub   # pi0.5's size where the disk holds two bundles, not three
    python benchmarks/bench_scale.py --from-results out/scale-1e8.json out/scale-1e9.json  # one table per run

A run that needs more disk at once than is free (``disk_needed``) stops before it builds anything.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import math
import os
import platform
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from _common import cpu_model, loadavg  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

COMMANDS = (
    "init", "inspect", "verify", "merge linear", "merge fisher", "merge ties",
    "export", "push", "pull", "pull (resumed after kill)", "verify (resumed pull)",
)
QUICK_PARAMS = 1e7  # the largest file (Ω̄, 40 MB) is large enough for the killed pull to leave tens of MB of it
SAMPLE_S = 0.02
GB = 1e9


# ---------------------------------------------------------------------------- shapes
def _round8(x: float) -> int:
    return max(8, int(round(x / 8)) * 8)


def pi05_shapes(params: float) -> dict[str, tuple[int, ...]]:
    """pi0.5-like tensor names and shapes, every width scaled so the total is about ``params``."""

    def build(s: float) -> dict[str, tuple[int, ...]]:
        d, mlp, vocab, hd = _round8(2048 * s), _round8(16384 * s), _round8(257152 * s), _round8(256 * s)
        vd, vmlp, ed, emlp = _round8(1152 * s), _round8(4304 * s), _round8(1024 * s), _round8(4096 * s)
        heads, kv = 8, 1
        out: dict[str, tuple[int, ...]] = {}
        lm = "paligemma_with_expert.paligemma.model.language_model"
        out[f"{lm}.embed_tokens.weight"] = (vocab, d)
        out[f"{lm}.norm.weight"] = (d,)
        for i in range(18):
            p = f"{lm}.layers.{i}"
            out.update({
                f"{p}.self_attn.q_proj.weight": (heads * hd, d), f"{p}.self_attn.k_proj.weight": (kv * hd, d),
                f"{p}.self_attn.v_proj.weight": (kv * hd, d), f"{p}.self_attn.o_proj.weight": (d, heads * hd),
                f"{p}.mlp.gate_proj.weight": (mlp, d), f"{p}.mlp.up_proj.weight": (mlp, d), f"{p}.mlp.down_proj.weight": (d, mlp),
                f"{p}.input_layernorm.weight": (d,), f"{p}.post_attention_layernorm.weight": (d,),
            })
        vt = "paligemma_with_expert.paligemma.model.vision_tower.vision_model"
        out[f"{vt}.embeddings.patch_embedding.weight"] = (vd, 3, 14, 14)
        out[f"{vt}.embeddings.patch_embedding.bias"] = (vd,)
        out[f"{vt}.embeddings.position_embedding.weight"] = (256, vd)
        for i in range(27):
            p = f"{vt}.encoder.layers.{i}"
            for proj in ("q_proj", "k_proj", "v_proj", "out_proj"):
                out[f"{p}.self_attn.{proj}.weight"] = (vd, vd)
                out[f"{p}.self_attn.{proj}.bias"] = (vd,)
            out.update({f"{p}.mlp.fc1.weight": (vmlp, vd), f"{p}.mlp.fc1.bias": (vmlp,), f"{p}.mlp.fc2.weight": (vd, vmlp), f"{p}.mlp.fc2.bias": (vd,)})
            for ln in ("layer_norm1", "layer_norm2"):
                out[f"{p}.{ln}.weight"] = (vd,)
                out[f"{p}.{ln}.bias"] = (vd,)
        out[f"{vt}.post_layernorm.weight"] = (vd,)
        out[f"{vt}.post_layernorm.bias"] = (vd,)
        out["paligemma_with_expert.paligemma.model.multi_modal_projector.linear.weight"] = (d, vd)
        out["paligemma_with_expert.paligemma.model.multi_modal_projector.linear.bias"] = (d,)
        ex = "paligemma_with_expert.gemma_expert.model"
        for i in range(18):
            p = f"{ex}.layers.{i}"
            out.update({
                f"{p}.self_attn.q_proj.weight": (heads * hd, ed), f"{p}.self_attn.k_proj.weight": (kv * hd, ed),
                f"{p}.self_attn.v_proj.weight": (kv * hd, ed), f"{p}.self_attn.o_proj.weight": (ed, heads * hd),
                f"{p}.mlp.gate_proj.weight": (emlp, ed), f"{p}.mlp.up_proj.weight": (emlp, ed), f"{p}.mlp.down_proj.weight": (ed, emlp),
                # pi0.5's adaptive RMSNorm: a dense layer from the time embedding to scale, shift, gate
                f"{p}.input_layernorm.dense.weight": (3 * ed, ed), f"{p}.input_layernorm.dense.bias": (3 * ed,),
                f"{p}.post_attention_layernorm.dense.weight": (3 * ed, ed), f"{p}.post_attention_layernorm.dense.bias": (3 * ed,),
            })
        out[f"{ex}.norm.dense.weight"] = (3 * ed, ed)
        out[f"{ex}.norm.dense.bias"] = (3 * ed,)
        out.update({
            "action_in_proj.weight": (ed, 32), "action_in_proj.bias": (ed,), "action_out_proj.weight": (32, ed),
            "action_out_proj.bias": (32,), "time_mlp_in.weight": (ed, ed), "time_mlp_in.bias": (ed,),
            "time_mlp_out.weight": (ed, ed), "time_mlp_out.bias": (ed,),
        })
        return out

    full = sum(math.prod(s) for s in build(1.0).values())
    s = math.sqrt(params / full)
    for _ in range(3):  # rounding to multiples of 8 moves the count; two corrections are plenty
        got = sum(math.prod(x) for x in build(s).values())
        s *= math.sqrt(params / got)
    return build(s)


# ---------------------------------------------------------------------------- synthetic tensors
def _tensor_set(shapes: dict[str, tuple[int, ...]], dtype: str, seed: int, positive: bool):
    """A lazy TensorSet of deterministic tensors: each made when written, never all in memory."""
    import torch

    from sambar_artifacts.tensor_read import TensorInfo, TensorSet

    names = sorted(shapes)
    tdtype = {"F32": torch.float32, "BF16": torch.bfloat16}[dtype]

    class Synthetic(TensorSet):
        def __iter__(self) -> Iterator[str]:
            return iter(names)

        def __len__(self) -> int:
            return len(names)

        def info(self, name: str) -> TensorInfo:
            return TensorInfo(dtype, shapes[name])

        def __getitem__(self, name: str) -> torch.Tensor:
            g = torch.Generator().manual_seed(seed * 100_003 + names.index(name))
            t = torch.rand(shapes[name], generator=g)
            if not positive:
                t.sub_(0.5).mul_(0.04)
            else:
                t.add_(1e-3)  # Ω̄ > 0 everywhere, as a Fisher diagonal of a real policy nearly is
            return t.to(tdtype)

    return Synthetic()


def _tasks(names: list[str]) -> list[dict]:
    from sambar_artifacts.bundle import task_entry

    return [task_entry(n, f"do {n}", "pretrain") for n in names]


PROV = {"granularity": "batch", "batch_size": 32, "num_batches": 8, "loss": "flow-matching", "seed": 0}


def build_checkpoint(folder: Path, omega: Path, shapes: dict, dtype: str, shard_bytes: int) -> None:
    """A LeRobot/HF-style sharded weights folder and a float32 Ω̄ file beside it (atomic enough: a bench input)."""
    from sambar_artifacts.importance_file import PROVENANCE_METADATA_KEY
    from sambar_artifacts.tensor_write import write_safetensors, write_sharded

    folder.mkdir(parents=True)
    w = _tensor_set(shapes, dtype, 1, False)
    write_sharded(folder, "model", w.infos(), w.__getitem__, shard_bytes)
    imp = _tensor_set(shapes, "F32", 2, True)
    write_safetensors(omega, imp.infos(), imp.__getitem__, {PROVENANCE_METADATA_KEY: json.dumps(PROV)})


def build_bundle(path: Path, shapes: dict, dtype: str, seed: int, tasks: list[str], importance: bool = True) -> None:
    from sambar_artifacts.bundle import Bundle

    Bundle.create(
        _tensor_set(shapes, dtype, seed, False), policy={"family": "generic", "config": {"bench": True}},
        importance=_tensor_set(shapes, "F32", seed + 1, True) if importance else None, provenance=PROV, tasks=_tasks(tasks),
    ).save(path)


LEROBOT_BLOB = {
    "lerobot": {"type": "pi05"},
    "config": {"type": "pi05", "input_features": {}, "output_features": {}, "device": "cpu"},
    "processors": {"policy_preprocessor.json": {"name": "policy_preprocessor", "steps": []}},
    "processor_state": {},
}


def build_export_bundle(a: Path, path: Path) -> None:
    """A's weights under a lerobot policy config, without Ω̄ (export writes only the weights)."""
    from sambar_artifacts.bundle import Bundle

    Bundle.load(a).derive(
        operation={"kind": "init", "method": None}, policy={"family": "lerobot", "config": LEROBOT_BLOB}, drop_importance=True,
    ).save(path)


# ---------------------------------------------------------------------------- measuring
def _tree(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                todo += [int(c) for c in Path(f"/proc/{p}/task/{task}/children").read_text().split()]
        except OSError:
            pass
    return out


def _rss_anon_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("RssAnon:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _partial_bytes(cache: Path) -> int:
    """Bytes in partial downloads under a Hub cache: sambar's resumable ``.sambar-partial`` files
    and the client's ``.incomplete`` ones."""
    total = 0
    for pattern in ("*.sambar-partial", "*.incomplete"):
        for f in cache.rglob(pattern):
            with contextlib.suppress(FileNotFoundError):
                total += f.stat().st_size
    return total


def run_measured(cmd: list[str], env: dict | None = None, watch: Callable[[subprocess.Popen], bool] | None = None) -> dict:
    """Run ``cmd``; wall and CPU seconds of its process tree and the peak sum of RssAnon over it.

    ``watch`` is called every sample; when it returns True the process group is killed (SIGKILL).
    """
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    peak = [0]
    killed = [False]
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], sum(_rss_anon_kb(p) for p in _tree(proc.pid)))
            if watch is not None and not killed[0] and watch(proc):
                os.killpg(proc.pid, signal.SIGKILL)
                killed[0] = True
            done.wait(SAMPLE_S)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    output = proc.stdout.read().decode(errors="replace") if proc.stdout else ""
    rc = proc.wait()
    wall = time.perf_counter() - t0
    done.set()
    th.join()
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (ru.ru_utime - ru0.ru_utime) + (ru.ru_stime - ru0.ru_stime)
    return {"rc": rc, "seconds": wall, "cpu_seconds": cpu, "peak_anon_kb": peak[0], "killed": killed[0], "output": output[-2000:]}


def _files(path: Path) -> list[Path]:
    return sorted(p for p in path.rglob("*") if p.is_file())


def _bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in _files(path))


def copy_cmd(src: Path, dst: Path) -> list[str]:
    """``cp -r`` then ``sync`` (fsync) of every copied file: what a command that writes its output pays at least."""
    return ["sh", "-c", 'cp -r "$1" "$2" && find "$2" -type f -exec sync {} +', "copy", str(src), str(dst)]


def cat_cmd(src: Path) -> list[str]:
    return ["sh", "-c", 'find "$1" -type f -exec cat {} + > /dev/null', "cat", str(src)]


# ---------------------------------------------------------------------------- the run
# The groups of commands --skip can leave out: at pi0.5's size the merges need three bundles and
# a set of weights on disk at once, the Hub's round trip three (A, the server's copy, the cache).
SKIPPABLE = {
    "merges": ("merge linear", "merge fisher", "merge ties"),
    "hub": ("push", "pull", "pull (resumed after kill)", "verify (resumed pull)"),
}


def disk_needed(weight_bytes: int, omega_bytes: int, skip: frozenset[str] = frozenset()) -> int:
    """The most bytes the run holds on disk at once (the baseline's copy is removed before its command runs)."""
    bundle = weight_bytes + omega_bytes
    phases = [2 * bundle, bundle + 2 * weight_bytes]  # init: the source and its copy, then A; export: A, E, the copy or X
    if "merges" not in skip:
        phases.append(3 * bundle + weight_bytes)  # A, B, P's weights, the copy of A or the merge's output
    if "hub" not in skip:
        phases.append(3 * bundle)  # A, the server's storage, the copy of A or the cache
    return max(phases)


def run(params: float, dtype: str, work: Path, log: Callable[[str], None] = print, partial: Path | None = None,
        skip: frozenset[str] = frozenset()) -> dict:
    """Build the inputs under ``work`` and measure every command (but the groups in ``skip``);
    ``partial`` gets the rows so far after each one."""
    from hubserver import HubServer

    shapes = pi05_shapes(params)
    from sambar_artifacts.tensor_read import TensorInfo

    infos = {k: TensorInfo(dtype, s) for k, s in shapes.items()}
    largest = max(TensorInfo("F32", s).nbytes for s in shapes.values())  # Ω̄ is float32: its largest tensor is the largest
    n_params = sum(math.prod(s) for s in shapes.values())
    weight_bytes = sum(i.nbytes for i in infos.values())
    need, free = disk_needed(weight_bytes, 4 * n_params, skip), shutil.disk_usage(work).free
    if need > free * 0.97:
        raise SystemExit(f"bench_scale: {params:g} parameters need about {need / GB:.0f} GB under {work} at once, "
                         f"{free / GB:.0f} GB are free (--skip merges,hub needs {disk_needed(weight_bytes, 4 * n_params, frozenset(SKIPPABLE)) / GB:.0f} GB)")
    shard_bytes = weight_bytes // 3 + 1  # 3 shards, as a 14 GB pi0.5 export at the Hub's 5 GB default
    sambar = [sys.executable, "-m", "sambar_cli"]

    server = HubServer(storage_dir=str(work / "hub-storage")).start()
    hf_home = work / "hf-home"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HF_", "HUGGING"))}
    env.update(HF_ENDPOINT=server.url, HF_HOME=str(hf_home), HF_TOKEN=server.token, HF_HUB_DISABLE_XET="1",
               HF_HUB_DISABLE_TELEMETRY="1", HF_HUB_DISABLE_PROGRESS_BARS="1", HF_HUB_ETAG_TIMEOUT="5")
    rows: dict[str, dict] = {}
    meta = {"load": [loadavg()]}

    def baseline(cmd: list[str], name: str, cleanup: list[Path] = ()) -> dict:
        base = run_measured(cmd)
        for p in cleanup:
            shutil.rmtree(p, ignore_errors=True)
        if base["rc"] != 0:
            raise RuntimeError(f"{name}: baseline failed: {base['output']}")
        return base

    def measure(name: str, cmd: list[str], copy: list[str] | dict, handled: int, cleanup: list[Path] = (), watch=None, ok_rc=(0,)) -> dict:
        base = copy if isinstance(copy, dict) else baseline(copy, name, cleanup)  # a dict: measured earlier
        r = run_measured(cmd, env=env, watch=watch)
        if r["rc"] not in ok_rc and not r["killed"]:
            raise RuntimeError(f"{name}: {' '.join(cmd[2:])} failed (rc {r['rc']}):\n{r['output']}")
        r.update(copy_seconds=base["seconds"], copy_cpu_seconds=base["cpu_seconds"], handled_bytes=handled)
        rows[name] = r
        if partial is not None:  # a run stopped half way (a busy machine) still leaves what it measured
            atomic_json(partial, {"params": n_params, "dtype": dtype, "largest_bytes": largest, "rows": rows, "meta": meta,
                                  "version_peak_anon_kb": version["peak_anon_kb"], "partial": True})
        meta["load"].append(loadavg().split()[0])
        log(f"  {name}: {r['seconds']:.2f} s = {r['seconds'] / base['seconds']:.2f}× copy ({base['seconds']:.2f} s), "
            f"CPU {r['cpu_seconds']:.1f} s, peak anon {r['peak_anon_kb'] / 1024:.0f} MiB (load {meta['load'][-1]})")
        return r

    def _result() -> dict:
        return {
            "params": n_params, "dtype": dtype, "tensors": len(shapes), "largest_bytes": largest, "weight_bytes": weight_bytes,
            "bundle_bytes": a_bytes, "shards": math.ceil(weight_bytes / shard_bytes), "version_peak_anon_kb": version["peak_anon_kb"],
            "version_seconds": version["seconds"], "rows": rows, "resume": resume, "meta": meta, "skipped": sorted(skip),
        }

    try:
        version = run_measured([*sambar, "--version"], env=env)
        t0 = time.perf_counter()
        src, omega = work / "ckpt", work / "omega.safetensors"
        build_checkpoint(src, omega, shapes, dtype, shard_bytes)
        (work / "tasks.json").write_text(json.dumps([{"name": "pick", "instruction": "pick", "role": "pretrain"}]))
        log(f"  built the sharded checkpoint in {time.perf_counter() - t0:.0f} s")
        a = work / "A"
        src_all = work / "src"  # the copy of init reads and writes the shards and Ω̄ alike
        src_all.mkdir()
        for f in [*_files(src), omega]:
            os.link(f, src_all / f.name)
        measure("init", [*sambar, "init", str(src), "--importance", str(omega), "--tasks", str(work / "tasks.json"),
                         "--config", '{"bench": true}', "-o", str(a)], copy_cmd(src_all, work / "copy"), _bytes(src_all), [work / "copy"])
        shutil.rmtree(src_all)
        shutil.rmtree(src)
        omega.unlink()
        a_bytes = _bytes(a)
        measure("inspect", [*sambar, "inspect", str(a)], cat_cmd(a), a_bytes)
        measure("verify", [*sambar, "verify", str(a)], cat_cmd(a), a_bytes)
        if "merges" not in skip:
            t0 = time.perf_counter()
            b, p = work / "B", work / "P"
            build_bundle(b, shapes, dtype, 10, ["place"])
            build_bundle(p, shapes, dtype, 20, ["pick", "place"], importance=False)  # ties' base: its weights only
            log(f"  built B and P in {time.perf_counter() - t0:.0f} s")
            out = work / "M"
            for method, extra in (("linear", []), ("fisher", []), ("ties", ["--base", str(p)])):
                measure(f"merge {method}", [*sambar, "merge", str(a), str(b), "-m", method, *extra, "-o", str(out), "--no-progress"],
                        copy_cmd(a, work / "copy"), a_bytes, [work / "copy"])
                shutil.rmtree(out)
            shutil.rmtree(b)
            shutil.rmtree(p)
        e = work / "E"
        build_export_bundle(a, e)
        e_weights = work / "E-weights"
        e_weights.mkdir()
        for f in _files(e):
            if f.name.startswith("model"):
                os.link(f, e_weights / f.name)
        measure("export", [*sambar, "export", str(e), "-o", str(work / "X")], copy_cmd(e_weights, work / "copy"), _bytes(e_weights), [work / "copy"])
        for d in (e, e_weights, work / "X"):
            shutil.rmtree(d)
        resume = None
        if "hub" in skip:
            return _result()
        repo = "bench/pi05-scale"
        measure("push", [*sambar, "push", str(a), repo], copy_cmd(a, work / "copy"), a_bytes, [work / "copy"])
        measure("pull", [*sambar, "pull", repo, str(work / "pulled")], copy_cmd(a, work / "copy"), a_bytes, [work / "copy"])
        shutil.rmtree(work / "pulled")
        shutil.rmtree(hf_home / "hub", ignore_errors=True)  # a cold cache: the killed pull downloads again
        # The resumed pull's copy runs now, while the cache is empty: then the disk holds three
        # bundles at most (A, the server's, the cache's), not four.
        resumed_copy = baseline(copy_cmd(a, work / "copy"), "pull (resumed after kill)", [work / "copy"])

        # The killed pull: the server holds the largest file's body half way; once the partial file
        # holds those bytes, the pull's process group gets SIGKILL.
        big = max(_files(a), key=lambda f: f.stat().st_size)
        server.stall_download_after_bytes = big.stat().st_size // 2
        server.stall_release.clear()
        server.stall_reached.clear()

        stalled_at: list[float] = []

        def half_done(_proc: subprocess.Popen) -> bool:
            # The partial file grows as the body comes: kill once it holds the bytes the server
            # sent (within 16 MiB), or 2 s after the body stopped.
            if not server.stall_reached.is_set():
                return False
            stalled_at[:1] = stalled_at[:1] or [time.perf_counter()]
            part = _partial_bytes(hf_home / "hub")
            return part >= server.stall_download_after_bytes - (16 << 20) or time.perf_counter() - stalled_at[0] > 2

        killed = run_measured([*sambar, "pull", repo, str(work / "pulled")], env=env, watch=half_done)
        server.stall_download_after_bytes = None
        server.stall_release.set()
        if not killed["killed"]:
            raise RuntimeError(f"the pull to kill finished first: {killed['output']}")
        partial_bytes = _partial_bytes(hf_home / "hub")
        ranged = len([r for r in server.requests if r.get("status") == 206])
        measure("pull (resumed after kill)", [*sambar, "pull", repo, str(work / "pulled")], resumed_copy, a_bytes)
        resumed_ranges = len([r for r in server.requests if r.get("status") == 206]) - ranged
        measure("verify (resumed pull)", [*sambar, "verify", str(work / "pulled")], cat_cmd(work / "pulled"), a_bytes)
        orphans = _partial_bytes(hf_home / "hub")  # what no later pull will use
        resume = {"killed_after_s": killed["seconds"], "partial_bytes_left": partial_bytes, "range_requests": resumed_ranges,
                  "orphan_bytes_after_rerun": orphans}
        return _result()
    finally:
        server.stall_release.set()
        server.stop()


def atomic_json(path: Path, data: dict) -> None:
    """Write ``data`` as JSON to ``path`` through a temporary file and a rename."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def export_before_after(params: float, dtype: str, work: Path, before: Path, rounds: int = 2, log: Callable[[str], None] = print) -> dict:
    """``export`` of one lerobot bundle by this tree and by an older one (``before``: packages under
    their import names, first on PYTHONPATH), alternately: peak anonymous memory and times.

    It settled a suspicion: ``save_file`` of ``Bundle.state_dict()`` does not hold the model in
    anonymous memory (the tensors map the bundle's files; safetensors writes from them), so a
    streamed rewrite gained nothing (docs/benchmarks-scale.md)."""
    shapes = pi05_shapes(params)
    from sambar_artifacts.bundle import Bundle
    from sambar_artifacts.tensor_read import TensorInfo

    Bundle.create(_tensor_set(shapes, dtype, 1, False), policy={"family": "lerobot", "config": LEROBOT_BLOB}, tasks=_tasks(["pick"])).save(work / "E")
    largest = max(TensorInfo(dtype, s).nbytes for s in shapes.values())
    weights = sum(TensorInfo(dtype, s).nbytes for s in shapes.values())
    envs = {"after": dict(os.environ), "before": {**os.environ, "PYTHONPATH": os.pathsep.join([str(before.resolve()), os.environ.get("PYTHONPATH", "")])}}
    out: dict[str, list[dict]] = {k: [] for k in envs}
    for _ in range(rounds):
        for k, env in envs.items():
            r = run_measured([sys.executable, "-m", "sambar_cli", "export", str(work / "E"), "-o", str(work / "X")], env=env)
            if r["rc"] != 0:
                raise RuntimeError(f"export ({k}): {r['output']}")
            shutil.rmtree(work / "X")
            out[k].append(r)
            log(f"  export ({k}): {r['seconds']:.1f} s, CPU {r['cpu_seconds']:.1f} s, peak anon {r['peak_anon_kb'] / 1024:.0f} MiB")
    return {"largest_weight_bytes": largest, "weight_bytes": weights, "runs": out}


# ---------------------------------------------------------------------------- report
# The memory goal's fixed budget (docs/benchmarks-scale.md): `--version`'s 10 MiB, torch's 133 MiB
# where it is imported, the writer's two 16 MiB staging buffers and the merges' chunk buffers.
TORCH_COMMANDS = ("init", "merge linear", "merge fisher", "merge ties", "export")
BUDGET_MIB = {"torch": 190, "other": 90}


def memory_goal_bytes(name: str, largest: int) -> int:
    """The goal for a command's peak anonymous memory: 2 × the largest tensor + the fixed budget."""
    return 2 * largest + BUDGET_MIB["torch" if name in TORCH_COMMANDS else "other"] * 2**20


def ratios(res: dict) -> dict[str, dict[str, float]]:
    """Per command: × copy, CPU s per GB, (peak anon − --version's) ÷ the largest tensor."""
    out = {}
    for name, r in res["rows"].items():
        out[name] = {
            "x_copy": r["seconds"] / r["copy_seconds"],
            # CPU seconds over the copy's: what the scheduler cannot inflate (a niced run on a busy
            # machine waits for a core far longer than it computes).
            "cpu_x_copy": r["cpu_seconds"] / max(r["copy_cpu_seconds"], 1e-3),
            "cpu_s_per_gb": r["cpu_seconds"] / (r["handled_bytes"] / GB),
            "anon_x_largest": max(0, r["peak_anon_kb"] - res["version_peak_anon_kb"]) * 1024 / res["largest_bytes"],
            "anon_x_goal": r["peak_anon_kb"] * 1024 / memory_goal_bytes(name, res["largest_bytes"]),
            "seconds": r["seconds"], "copy_seconds": r["copy_seconds"], "peak_anon_mib": r["peak_anon_kb"] / 1024,
        }
    return out


def render(res: dict) -> str:
    m = res["meta"]
    if res.get("partial"):  # stopped half way: only what the rows say
        res = {"tensors": "?", "dtype": res["dtype"], "shards": 3, "weight_bytes": float("nan"), "bundle_bytes": float("nan"), **res}
    lines = [
        f"{res['params'] / 1e9:.3g}B parameters ({res['tensors']} tensors, weights {res['dtype']} in {res['shards']} shards, "
        f"{res['weight_bytes'] / GB:.2f} GB; bundle {res['bundle_bytes'] / GB:.2f} GB with Ω̄; largest tensor "
        f"{res['largest_bytes'] / 2**20:.0f} MiB as float32). `sambar --version` peaks at {res['version_peak_anon_kb'] / 1024:.0f} MiB anonymous. "
        f"{m.get('date', '')} on {m.get('machine', '')}; 1-minute load {', '.join(m['load'])} (start, after each command).",
        "",
        "| command | wall (s) | copy (s) | × copy | CPU (s) | CPU ÷ copy's | CPU s / GB | peak anon (MiB) | (peak − `--version`) ÷ largest |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, r in ratios(res).items():
        lines.append(
            f"| {name} | {r['seconds']:.2f} | {r['copy_seconds']:.2f} | {r['x_copy']:.2f} | {res['rows'][name]['cpu_seconds']:.1f} | "
            f"{r['cpu_x_copy']:.1f} | {r['cpu_s_per_gb']:.2f} | {r['peak_anon_mib']:.0f} | {r['anon_x_largest']:.2f} |"
        )
    if res.get("skipped"):
        lines += ["", f"Not run (`--skip {','.join(res['skipped'])}`): {', '.join(n for g in res['skipped'] for n in SKIPPABLE[g])}."]
    rs = res.get("resume")
    lines += [] if rs is None else ["", f"Killed pull: SIGKILL after {rs['killed_after_s']:.1f} s with {rs['partial_bytes_left'] / GB:.3f} GB in the cache's partial file; "
              f"the rerun made {rs['range_requests']} ranged request(s) (HTTP 206: a resumed download), its bundle verifies, and "
              f"{rs.get('orphan_bytes_after_rerun', float('nan')) / GB:.3f} GB of partial files were left in the Hub cache."]
    return "\n".join(lines)


def render_growth(results: list[dict]) -> str:
    """One row per command across runs (smallest first): wall, CPU s per GB, × copy and peak anon,
    and how the wall grew against the bytes."""
    results = sorted(results, key=lambda r: r["params"])
    label = " → ".join(f"{r['params'] / 1e9:.2g}B" for r in results)
    grew = [r["bundle_bytes"] / results[0]["bundle_bytes"] for r in results[1:]]
    sizes = " → ".join(f"{r['bundle_bytes'] / GB:.2f}" for r in results)
    lines = [
        f"Bundles of {sizes} GB "
        f"({', '.join(f'{g:.1f}×' for g in grew)} the bytes of the first); – where a run left the command out.",
        "",
        f"| command | wall, {label} (s) | wall grew | CPU s / GB | × copy | peak anon (MiB) |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    rs = [ratios(r) for r in results]

    def cells(key: str, fmt: str, name: str) -> str:
        return " → ".join(format(r[name][key], fmt) if name in r else "–" for r in rs)

    for name in (n for n in COMMANDS if any(n in r for r in rs)):
        present = [r[name]["seconds"] for r in rs if name in r]
        growth = " → ".join(f"{x / present[0]:.1f}×" for x in present[1:]) if len(present) > 1 else "–"
        lines.append(f"| {name} | {cells('seconds', '.1f', name)} | {growth} | {cells('cpu_s_per_gb', '.2f', name)} | "
                     f"{cells('x_copy', '.2f', name)} | {cells('peak_anon_mib', '.0f', name)} |")
    return "\n".join(lines)


def plot(results: list[dict], out: Path) -> None:
    """A PNG: × copy and peak anonymous memory ÷ its goal, per command, one bar per run, with the
    goals (1.2× the copy; 2× the largest tensor + the fixed budget)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in COMMANDS if any(n in r["rows"] for r in results)]  # a run with --skip has gaps
    fig, axes = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    width = 0.8 / len(results)
    for j, res in enumerate(results):
        rs = ratios(res)
        xs = [i + (j - (len(results) - 1) / 2) * width for i in range(len(names))]
        label = f"{res['params'] / 1e9:.3g}B ({res['bundle_bytes'] / GB:.2f} GB bundle)"
        axes[0].bar(xs, [rs[n]["x_copy"] if n in rs else 0 for n in names], width, label=label)
        axes[1].bar(xs, [rs[n]["anon_x_goal"] if n in rs else 0 for n in names], width, label=label)
    axes[0].axhline(1.2, color="k", ls="--", lw=1, label="goal: 1.2× the copy")
    axes[0].set_yscale("log")
    axes[0].set_ylabel("wall ÷ copy of the same bytes")
    axes[1].axhline(1.0, color="k", ls="--", lw=1, label="goal: 2× the largest tensor + the fixed budget")
    axes[1].set_ylabel("peak anon ÷ its goal")
    axes[1].set_xticks(range(len(names)), names, rotation=30, ha="right")
    for ax in axes:
        ax.legend(fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"bench_scale on {results[-1]['meta'].get('machine', '')}", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", type=float, default=1e8, help="parameter count of the synthetic checkpoint (e.g. 1e8, 1e9, 3.6e9)")
    ap.add_argument("--quick", action="store_true", help=f"{QUICK_PARAMS:g} parameters: checks that everything runs")
    ap.add_argument("--dtype", choices=("f32", "bf16"), default="f32", help="weights' dtype (Ω̄ is always float32)")
    ap.add_argument("--tmp", default=None, help="parent directory of the work directory (default: system temp)")
    ap.add_argument("--json", default=None, help="also write the raw results to this file")
    ap.add_argument("--skip", default="", help=f"leave out these groups, comma-separated ({', '.join(SKIPPABLE)}): for a disk too small for them")
    ap.add_argument("--from-results", nargs="+", help="print the tables of earlier --json files")
    ap.add_argument("--plot", type=Path, default=None, help="with --from-results: also draw them into this PNG")
    ap.add_argument("--export-before", type=Path, default=None,
                    help="only export, by this tree and by the older tree in DIR (its packages under their import names), alternately")
    args = ap.parse_args()
    if args.export_before is not None:
        params = QUICK_PARAMS if args.quick else args.params
        with tempfile.TemporaryDirectory(prefix="sambar-bench-scale-", dir=args.tmp) as tmp:
            res = export_before_after(params, {"f32": "F32", "bf16": "BF16"}[args.dtype], Path(tmp), args.export_before)
        for k, runs in res["runs"].items():
            peak = max(r["peak_anon_kb"] for r in runs) * 1024
            print(f"export, {k}: peak anon {peak / 2**20:.0f} MiB = {peak / res['weight_bytes']:.2f} × the weights, "
                  f"{peak / res['largest_weight_bytes']:.2f} × the largest weight; CPU {min(r['cpu_seconds'] for r in runs):.1f} s (min)")
        if args.json:
            atomic_json(Path(args.json), res)
        return
    if args.from_results:
        loaded = [json.loads(Path(f).read_text()) for f in args.from_results]
        for res in loaded:
            print(render(res), end="\n\n")
        if len(loaded) > 1:
            print(render_growth(loaded), end="\n\n")
        if args.plot:
            plot(loaded, args.plot)
        return
    params = QUICK_PARAMS if args.quick else args.params
    skip = frozenset(g for g in args.skip.split(",") if g)
    if skip - SKIPPABLE.keys():
        ap.error(f"--skip: unknown group(s) {', '.join(sorted(skip - SKIPPABLE.keys()))} (known: {', '.join(SKIPPABLE)})")
    with tempfile.TemporaryDirectory(prefix="sambar-bench-scale-", dir=args.tmp) as tmp:
        print(f"bench_scale: {params:g} parameters under {tmp}", flush=True)
        res = run(params, {"f32": "F32", "bf16": "BF16"}[args.dtype], Path(tmp), log=lambda s: print(s, flush=True),
                  partial=Path(args.json) if args.json else None, skip=skip)
    import torch

    res["meta"].update(
        date=_dt.date.today().isoformat(), argv=" ".join(sys.argv[1:]),
        machine=f"{cpu_model()}, {os.cpu_count()} cores, Linux {platform.release()}, Python {platform.python_version()}, torch {torch.__version__}",
    )
    print()
    print(render(res))
    if args.json:
        atomic_json(Path(args.json), res)


if __name__ == "__main__":
    main()
