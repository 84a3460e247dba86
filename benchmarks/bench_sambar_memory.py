"""SAMBAR state memory at scale: the peak RSS of one training step, plain AdamW vs SAMBAR.

Each case runs in a fresh child process (1 thread): a stack of ``nn.Linear(width, width)``
layers (residual, tanh; weights N(0, 0.02), the scale of a transformer's) reaching about N
parameters, fp32, a batch of 8 rows (activations are negligible next to the parameters). The
child takes ``VmRSS`` after its imports (torch, Sambar) as its baseline, builds the model (and
Sambar), runs warm-up steps (the first allocates AdamW's m and v), resets the high-water mark
(``/proc/self/clear_refs`` = 5) and runs one more step: forward, backward,
``augment_gradients``, AdamW step, ``dual_update``. The figure is ``VmHWM`` over that step minus
the baseline; the process's ``VmHWM`` from the start (model and Sambar construction included) is
kept too. Cases: ``adamw`` (no Sambar), ``sambar-fp32``, ``sambar-bf16``
(``Sambar(..., state_dtype=torch.bfloat16)``: θ* and q in bf16, u fp32).

θ* is the model's own weights (a stage starts at θ*; Sambar copies it) and Ω̄, Ω are drawn one
tensor at a time when Sambar asks for them (a mapping that generates them lazily, as a
memory-mapped bundle would serve them), so the peak is the training state, not the inputs.

The second measurement is the error bf16 state puts into the anchor z: a model trained for
``--drift-steps`` SAMBAR steps (AdamW, lr 1e-5, the paper's) from θ* = its N(0, 0.02) init,
importances from squared gradients on two data sets; then z (``Sambar.z``) under fp32 and bf16
state at the same θ, their max and RMS difference, next to the measured size of one AdamW step.

    python benchmarks/bench_sambar_memory.py                        # 0.1B, 0.2B, 0.4B (about 15 min on 2 cores)
    python benchmarks/bench_sambar_memory.py --write-docs           # and write docs/benchmarks-sambar.md's section
    python benchmarks/bench_sambar_memory.py --sizes 2e6 --width 256 --drift-steps 20 --json out.json   # seconds
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import torch  # noqa: E402
from _common import cpu_model, loadavg, reset_hwm, trim, write_section  # noqa: E402
from torch import nn  # noqa: E402

DOC_PATH = ROOT / "docs" / "benchmarks-sambar.md"
SECTION = "## SAMBAR state memory at scale"
CASES = ("adamw", "sambar-fp32", "sambar-bf16")
LR = 1e-5  # the paper's finetuning lr (docs/protocol.md)
BATCH = 8
GB = 1e9
# Extrapolation targets: 1B, and pi0.5 (lerobot/pi05_base, 3.6B parameters).
TARGETS = {"1B": 1e9, "pi0.5 (3.6B)": 3.6e9}
# Expected bytes per parameter (fp32 weights, grad, AdamW m and v = 16; SAMBAR fp32 +12, bf16 +8),
# used only to refuse sizes that would not fit before starting them.
EXPECTED_BPP = {"adamw": 16, "sambar-fp32": 28, "sambar-bf16": 24}


class Stack(nn.Module):
    """``layers`` residual blocks x + tanh(W x + b) of width ``width``."""

    def __init__(self, width: int, layers: int, device: str | torch.device = "cpu"):
        super().__init__()
        self.layers = nn.ModuleList(nn.Linear(width, width, device=device) for _ in range(layers))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = x + torch.tanh(layer(x))
        return x


def build_stack(n_params: float, width: int, seed: int = 0) -> Stack:
    """A :class:`Stack` of about ``n_params`` parameters, weights N(0, 0.02), biases 0."""
    layers = max(1, round(n_params / (width * width + width)))
    # Built on the meta device and filled in place: no kaiming pass over the weights first.
    model = Stack(width, layers, device="meta").to_empty(device="cpu")
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in model.layers:
            layer.weight.normal_(0.0, 0.02, generator=g)
            layer.bias.zero_()
    return model


class LazyImportance(Mapping[str, torch.Tensor]):
    """Fisher-like importance (squared standard normals), one tensor drawn per lookup."""

    def __init__(self, shapes: Mapping[str, torch.Size], seed: int):
        self._shapes = dict(shapes)
        self._seed = seed

    def __getitem__(self, key: str) -> torch.Tensor:
        g = torch.Generator().manual_seed(self._seed * 100_003 + list(self._shapes).index(key))
        return torch.randn(self._shapes[key], generator=g).square_()

    def __iter__(self) -> Iterator[str]:
        return iter(self._shapes)

    def __len__(self) -> int:
        return len(self._shapes)


def _status_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {key}")


def child(spec: dict) -> dict:
    """One case in this (fresh) process: the peak RSS of a training step over the post-import baseline."""
    torch.set_num_threads(1)
    from sambar_artifacts.sambar import Sambar

    trim()
    base_kb = _status_kb("VmRSS")
    model = build_stack(spec["n_params"], spec["width"])
    params = [p for p in model.parameters()]
    n = sum(p.numel() for p in params)
    opt = torch.optim.AdamW(params, lr=LR)
    sambar = None
    if spec["case"] != "adamw":
        dtype = torch.bfloat16 if spec["case"] == "sambar-bf16" else torch.float32
        shapes = {k: p.shape for k, p in model.named_parameters()}
        anchor = {k: p.detach() for k, p in model.named_parameters()}  # views of θ: Sambar copies them
        sambar = Sambar(model, anchor, LazyImportance(shapes, 1), LazyImportance(shapes, 2), state_dtype=dtype)
        del anchor
    x = torch.randn(BATCH, spec["width"], generator=torch.Generator().manual_seed(3))

    def step() -> None:
        model(x).square().mean().backward()
        if sambar is not None:
            sambar.augment_gradients()
        opt.step()
        opt.zero_grad()  # set_to_none (torch's default): gradients are freed between steps
        if sambar is not None:
            sambar.dual_update()

    t0 = time.perf_counter()
    for _ in range(spec["warmup"]):
        step()
    process_kb = _status_kb("VmHWM") - base_kb  # construction and warm-up steps included
    trim()
    reset = reset_hwm()
    t1 = time.perf_counter()
    step()
    step_s = time.perf_counter() - t1
    peak_kb = _status_kb("VmHWM") - base_kb
    trim()
    held_kb = _status_kb("VmRSS") - base_kb
    return {"case": spec["case"], "n_params": n, "layers": len(model.layers), "width": spec["width"], "base_kb": base_kb,
            "hwm_reset": reset, "step_peak_bytes": peak_kb * 1024 if reset else None, "process_peak_bytes": process_kb * 1024,
            "held_bytes": held_kb * 1024, "warmup_s": t1 - t0, "step_s": step_s}


def run_child(spec: dict) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    r = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)], capture_output=True, text=True, env=env)
    if r.returncode != 0:
        raise SystemExit(f"child {spec} failed (rc {r.returncode}):\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def mem_available() -> int:
    """MemAvailable from /proc/meminfo, bytes."""
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no MemAvailable in /proc/meminfo")


# ---------------------------------------------------------------------------- bf16 error in z
def z_error(width: int, layers: int, steps: int, seed: int = 0) -> dict:
    """z under fp32 vs bf16 state after a real finetuning drift, next to one AdamW step's size."""
    from sambar_artifacts.sambar import Sambar

    torch.manual_seed(seed)
    model = build_stack(width * width * layers, width, seed)
    g = torch.Generator().manual_seed(seed + 1)
    # Two "tasks": inputs from different distributions, targets from fixed random maps.
    tasks = []
    for t in range(2):
        xs = torch.randn(64, width, generator=g) + 0.5 * t  # the same scale: Ω̄ and Ω of the same order
        ys = torch.tanh(xs @ (torch.randn(width, width, generator=g) / math.sqrt(width)))
        tasks.append((xs, ys))

    def loss(xs: torch.Tensor, ys: torch.Tensor) -> torch.Tensor:
        return (model(xs) - ys).square().mean()

    def fisher(xs: torch.Tensor, ys: torch.Tensor) -> dict[str, torch.Tensor]:
        acc = {k: torch.zeros_like(p) for k, p in model.named_parameters()}
        for i in range(0, len(xs), 8):  # the batch Fisher: squared minibatch gradients, averaged
            model.zero_grad()
            loss(xs[i : i + 8], ys[i : i + 8]).backward()
            for k, p in model.named_parameters():
                acc[k].addcmul_(p.grad, p.grad, value=8 / len(xs))
        model.zero_grad(set_to_none=True)
        return acc

    anchor = {k: p.detach().clone() for k, p in model.named_parameters()}
    prior, task = fisher(*tasks[0]), fisher(*tasks[1])
    opt = torch.optim.AdamW(model.parameters(), lr=LR)
    sambar = Sambar(model, anchor, prior, task)  # the run itself: fp32 state
    xs, ys = tasks[1]
    last_step = None
    for i in range(steps):
        j = (i * 16) % len(xs)
        loss(xs[j : j + 16], ys[j : j + 16]).backward()
        sambar.augment_gradients()
        before = [p.detach().clone() for p in model.parameters()] if i == steps - 1 else None
        opt.step()
        opt.zero_grad()
        sambar.dual_update()
        if before is not None:
            last_step = torch.cat([(p.detach() - b).abs().reshape(-1) for p, b in zip(model.parameters(), before)])
    assert last_step is not None
    theta = torch.cat([p.detach().reshape(-1) for p in model.parameters()])
    star = torch.cat([anchor[k].reshape(-1) for k, _ in model.named_parameters()])
    drift = theta - star
    out: dict = {"n_params": theta.numel(), "steps": steps, "lr": LR, "theta_abs_mean": float(star.abs().mean()), "theta_abs_max": float(star.abs().max()),
                 "step_abs_mean": float(last_step.mean()), "step_abs_median": float(last_step.median()),
                 "drift_rms": float(drift.square().mean().sqrt()), "drift_abs_max": float(drift.abs().max())}
    w = torch.cat([v.reshape(-1) for v in (sambar.w or {}).values()])
    out["w_median"], out["w_mean"] = float(w.median()), float(w.mean())

    def z_of(anchor_in: Mapping[str, torch.Tensor], dtype: torch.dtype) -> torch.Tensor:
        s = Sambar(model, anchor_in, prior, task, state_dtype=dtype)
        return torch.cat([v.reshape(-1) for v in s.z.values()])

    # Two anchors: θ* as trained (fp32 values), and θ* read from a bf16 checkpoint (already
    # bf16-representable, as pi0.5's published weights are), where bf16 state rounds only q.
    star_bf = {k: v.to(torch.bfloat16).float() for k, v in anchor.items()}
    for label, anchor_in in (("fp32 θ*", anchor), ("bf16-representable θ*", star_bf)):
        d = z_of(anchor_in, torch.bfloat16) - z_of(anchor_in, torch.float32)
        out[label] = {"max": float(d.abs().max()), "rms": float(d.square().mean().sqrt()), "mean_abs": float(d.abs().mean())}
    # w = 1 everywhere (SAMBAR w/o importance: z = θ*): the anchor's whole bf16 rounding, the bound.
    zs = [torch.cat([v.reshape(-1) for v in Sambar(model, anchor, None, None, use_importance=False, state_dtype=dt).z.values()])
          for dt in (torch.bfloat16, torch.float32)]
    d = zs[0] - zs[1]
    out["w = 1 (no importance, z = θ*)"] = {"max": float(d.abs().max()), "rms": float(d.square().mean().sqrt()), "mean_abs": float(d.abs().mean())}
    return out


# ---------------------------------------------------------------------------- report
def fit(rows: list[dict], case: str) -> dict:
    """Bytes per parameter of ``case``'s step peak at each size, and the least-squares line through them."""
    pts = [(r["n_params"], r["step_peak_bytes"]) for r in rows if r["case"] == case and r["step_peak_bytes"] is not None]
    if not pts:
        return {}
    if len(pts) == 1:
        return {"slope": pts[0][1] / pts[0][0], "intercept": 0.0}
    mx = sum(n for n, _ in pts) / len(pts)
    my = sum(b for _, b in pts) / len(pts)
    slope = sum((n - mx) * (b - my) for n, b in pts) / sum((n - mx) ** 2 for n, _ in pts)
    return {"slope": slope, "intercept": my - slope * mx}


def render(res: dict) -> str:
    rows = res["rows"]
    sizes = sorted({r["n_params"] for r in rows})
    by = {(r["case"], r["n_params"]): r for r in rows}
    resumed = f" (resuming a run of {res['resumed_from']}: its cases kept)" if res.get("resumed_from") else ""
    L = [f"`{res['command']}`, {res['date']}{resumed}, {res['wall_s']:.0f} s. Machine: {res['machine']}; torch {res['torch']}; "
         f"load average {res['load_start']} at the start, {res['load_end']} at the end (the 2 cores are shared; memory does not "
         "depend on the load).", "",
         f"Model: a stack of `nn.Linear({res['width']}, {res['width']})` residual blocks (x + tanh(Wx + b)), fp32, batch {BATCH}; "
         "one case per fresh child process, 1 thread. **Counter:** `VmHWM` (the kernel's RSS high-water mark, `/proc/self/status`) "
         "over one training step (forward, backward, `augment_gradients`, AdamW step, `dual_update`), reset to the current RSS "
         f"(`/proc/self/clear_refs` = 5) after {res['warmup']} warm-up step(s), minus the child's `VmRSS` after its imports (torch, "
         "`sambar_artifacts.sambar`). θ* is the model's own weights (Sambar copies it); Ω̄ and Ω are generated one tensor at a "
         "time as Sambar reads them, so the inputs do not count. B/param = peak bytes ÷ parameters.", "",
         "| params | layers | case | step peak | B/param | ÷ AdamW | process peak (construction included) | step time |",
         "|---:|---:|---|---:|---:|---:|---:|---:|"]
    for n in sizes:
        base = by.get(("adamw", n))
        for case in CASES:
            r = by.get((case, n))
            if r is None:
                continue
            pk = r["step_peak_bytes"]
            ratio = f"{pk / base['step_peak_bytes']:.3f}" if base and pk and base["step_peak_bytes"] else "—"
            L.append(f"| {n / 1e9:.3f}B | {r['layers']} | {case} | {pk / GB:.2f} GB | {pk / n:.2f} | {ratio} | "
                     f"{r['process_peak_bytes'] / GB:.2f} GB | {r['step_s']:.1f} s |")
    fits = {c: fit(rows, c) for c in CASES}
    L += ["", "Linear in N: the least-squares line through the sizes above (slope = bytes per parameter, intercept = "
          "what does not grow with N). **Extrapolated, not measured** (1B with SAMBAR needs about 28 GB, over this machine's "
          "24 GiB): slope × N + intercept.", "",
          "| case | slope (B/param) | intercept | " + " | ".join(f"{k}, extrapolated" for k in TARGETS) + " | ÷ AdamW |",
          "|---|---:|---:|" + "---:|" * len(TARGETS) + "---:|"]
    if max(sizes) < 1e8:  # the default sizes were not run: say what small ones cannot show
        L[-3] += (f" Only {len(sizes)} sizes up to {max(sizes) / 1e6:.0f}M parameters were run: at these sizes a step's RSS moves by "
                  "tens of MB from run to run (glibc's heap, torch's temporaries), which moves these slopes by a few B/param; "
                  "read the counted bytes below for the state itself.")
    for case in CASES:
        f = fits[case]
        if not f:
            continue
        ext = [f["slope"] * n + f["intercept"] for n in TARGETS.values()]
        ratio = f["slope"] / fits["adamw"]["slope"] if fits["adamw"] else float("nan")
        L.append(f"| {case} | {f['slope']:.2f} | {f['intercept'] / 1e6:+.0f} MB | " + " | ".join(f"{e / GB:.1f} GB" for e in ext)
                 + f" | {ratio:.3f} |")
    z = res["z"]
    L += ["", f"**bf16 error in z.** A {z['n_params'] / 1e6:.2f}M-parameter stack of the same kind (weights N(0, 0.02): "
          f"mean |θ*| = {z['theta_abs_mean']:.4f}) finetuned for {z['steps']} SAMBAR steps (AdamW, lr {LR:g}, fp32 state) on a "
          f"second task, Ω̄ and Ω squared minibatch gradients on the two tasks (w = Ω̄ / (Ω̄ + Ω + ε), the weight of θ* in z: median {z['w_median']:.2f}, mean {z['w_mean']:.2f}). Measured drift "
          f"‖θ − θ*‖: RMS {z['drift_rms']:.2e}, max {z['drift_abs_max']:.2e}; one AdamW step moved each coordinate by "
          f"{z['step_abs_mean']:.2e} on average (median {z['step_abs_median']:.2e}; ≈ lr, as Adam's normalised step should). z "
          "from `Sambar.z` at that θ, state_dtype bf16 minus fp32:", "",
          "| θ* given as | max \\|Δz\\| | RMS Δz | max in AdamW steps | RMS in AdamW steps |", "|---|---:|---:|---:|---:|"]
    for label in ("fp32 θ*", "bf16-representable θ*", "w = 1 (no importance, z = θ*)"):
        e = z[label]
        L.append(f"| {label} | {e['max']:.2e} | {e['rms']:.2e} | {e['max'] / z['step_abs_mean']:.2f} | {e['rms'] / z['step_abs_mean']:.2f} |")
    f, e, step = z["fp32 θ*"], z["bf16-representable θ*"], z["step_abs_mean"]
    L += ["", f"Reading it: bf16 state rounds θ* once, when Sambar is built, so z is off by a fixed amount, not by one that "
          f"grows with the steps: at most {f['max']:.1e} ({f['max'] / step:.1f} AdamW steps' worth), {f['rms']:.1e} RMS "
          f"({f['rms'] / step:.2f} steps), weighted by w, the share of θ* in z; the w = 1 row is the whole rounding of θ* "
          f"(at most 2⁻⁸ |θ*|: bf16 keeps 8 significant bits). Where θ* is already bf16 (a bf16 checkpoint) only q is rounded: at most {e['max']:.1e}. "
          "So bf16 θ* is acceptable where an anchor moved by up to that many steps in the coordinates the old tasks hold "
          "is: that is the rounding a bf16 deployment applies to θ anyway, and with a bf16 θ* it is exact. Keep fp32 "
          "state (the default) for anchors that must hold to fp32.", "", what_fits(fits)]
    return "\n".join(L) + "\n"


# Bytes per parameter the training state holds, counted from the tensors' dtypes (fp32 θ, grad,
# AdamW m and v; SAMBAR u fp32, θ* and q in the state dtype).
COUNTED_BPP = {"adamw": 16, "sambar-fp32": 16 + 12, "sambar-bf16": 16 + 4 + 2 + 2}


def what_fits(fits: dict, n: float = 3.6e9, gpu_gb: float = 80.0) -> str:
    """pi0.5 on one GPU and on 2 FSDP2 ranks: counted bytes per parameter next to the measured slopes."""
    L = [f"**What fits: pi0.5 ({n / 1e9:.1f}B parameters, all trained, fp32) on one {gpu_gb:.0f} GB GPU.** Bytes per parameter "
         "counted from the tensors (θ 4, grad 4, AdamW m and v 8; SAMBAR u 4 and θ*, q 4 + 4 in fp32 or 2 + 2 in bf16), the "
         "slope measured above, and the training state at 3.6B, before activations, the CUDA context and the allocator's "
         "slack. FSDP2 shards every one of these tensors: at 2 ranks each holds 0.500 of the training state (measured, "
         "[distributed.md](distributed.md)).", "",
         "| | counted B/param | measured B/param (CPU step peak) | 3.6B on one GPU | fits 80 GB? | 3.6B per rank, FSDP2 × 2 |",
         "|---|---:|---:|---:|---|---:|"]
    for case in CASES:
        c = COUNTED_BPP[case]
        one = c * n / GB
        slope = f"{fits[case]['slope']:.2f}" if fits.get(case) else "—"
        L.append(f"| {case} | {c} | {slope} | {one:.1f} GB | {'yes' if one < gpu_gb else '**no**'} | {one / 2:.1f} GB |")
    L += ["", f"So on one {gpu_gb:.0f} GB GPU full finetuning of pi0.5 fits with AdamW alone but not with SAMBAR, in fp32 or bf16 "
          "state; FSDP2 over 2 GPUs (or more) fits either, or train fewer parameters (`train_expert_only`: frozen parameters "
          "cost only their weights). Not in these counts: `sambar finetune` also keeps Ω̄ and Ω on the model's device for "
          "the stage's close (`stage.setup_stage`, 8 B per trained parameter in fp32); the bf16 state is "
          "`sambar finetune --state-dtype bfloat16` (or `Sambar(..., state_dtype=torch.bfloat16)`); and on CUDA AdamW's default `foreach` step allocates temporaries over all "
          "parameters (up to one more fp32 copy; `fused=True` avoids it). The CPU step peaks above exceed the counted "
          "bytes by AdamW's and backward's per-tensor temporaries and the allocator."]
    return "\n".join(L)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1e8,2e8,4e8", help="parameter counts, comma-separated (default 0.1B, 0.2B, 0.4B)")
    ap.add_argument("--width", type=int, default=4096, help="layer width (a 4096² layer is 64 MiB: above glibc's mmap threshold)")
    ap.add_argument("--warmup", type=int, default=1, help="steps before the measured one (the first allocates AdamW's state)")
    ap.add_argument("--max-peak-gb", type=float, default=14.0, help="refuse a size whose expected SAMBAR peak is above this")
    ap.add_argument("--drift-steps", type=int, default=300, help="finetuning steps before z is compared")
    ap.add_argument("--drift-width", type=int, default=1024)
    ap.add_argument("--drift-layers", type=int, default=4)
    ap.add_argument("--json", type=Path, help="dump the raw results here (rewritten after every case)")
    ap.add_argument("--resume", action="store_true", help="keep the cases already in --json and measure only the others")
    ap.add_argument("--write-docs", action="store_true", help=f"write the section of {DOC_PATH.relative_to(ROOT)}")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--from-json", type=Path, help="render (and with --write-docs write) results saved with --json; runs nothing")
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return
    if args.from_json:
        text = render(json.loads(args.from_json.read_text()))
        print(SECTION + "\n\n" + text)
        if args.write_docs:
            write_section(DOC_PATH, SECTION, text, title="# SAMBAR benchmarks")
        return

    def log(msg: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    sizes = [float(s) for s in args.sizes.split(",")]
    limit = min(args.max_peak_gb * GB, 0.7 * mem_available())
    too_big = [s for s in sizes if s * max(EXPECTED_BPP.values()) * 1.1 > limit]
    if too_big:
        raise SystemExit(f"sizes {too_big} would need more than {limit / GB:.1f} GB (--max-peak-gb, 70% of MemAvailable); pick smaller ones")
    res: dict = {"command": "python benchmarks/bench_sambar_memory.py" + ("" if len(sys.argv) == 1 else " " + " ".join(sys.argv[1:])),
                 "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "load_start": loadavg(),
                 "machine": f"{os.cpu_count()} CPUs ({cpu_model()}), {mem_available() / GB:.1f} GB available",
                 "torch": torch.__version__, "width": args.width, "warmup": args.warmup, "rows": []}
    if args.resume and args.json and args.json.exists():
        old = json.loads(args.json.read_text())
        res["rows"] = [r for r in old["rows"] if r.get("width") == args.width]
        res["resumed_from"] = old["date"]
    done = {(r["case"], r["layers"]) for r in res["rows"]}
    for s in sizes:
        for case in CASES:  # one at a time: two large children side by side would not fit
            if (case, max(1, round(s / (args.width * args.width + args.width)))) in done:  # build_stack's layer count
                continue
            log(f"{case} at {s:.3g} parameters")
            r = run_child({"case": case, "n_params": s, "width": args.width, "warmup": args.warmup})
            log(f"  step peak {r['step_peak_bytes'] / GB if r['step_peak_bytes'] else float('nan'):.2f} GB")
            res["rows"].append(r)
            if args.json:  # after every case: a long run that is stopped keeps what it measured
                args.json.write_text(json.dumps(res, indent=1))
    log("bf16 error in z")
    torch.set_num_threads(1)
    res["z"] = z_error(args.drift_width, args.drift_layers, args.drift_steps)
    res["load_end"] = loadavg()
    res["wall_s"] = time.perf_counter() - t0
    text = render(res)
    print(SECTION + "\n\n" + text)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    if args.write_docs:
        write_section(DOC_PATH, SECTION, text, title="# SAMBAR benchmarks")
        log(f"wrote {DOC_PATH}")


if __name__ == "__main__":
    main()
