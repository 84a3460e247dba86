"""Importance throughput: batch Fisher vs plain forward + backward, per-sample Fisher vs batch Fisher.

Two ratios per model, each of two sides timed back to back in this one process, interleaved
(A B, then B A, ...), ``--rounds`` rounds of about a second each (as many calls of each side,
alternating, as fill it: ``ROUND_SECONDS``); a ratio is reported as the minimum and the median
of the per-round ratios (the goal is judged on the minimum), with each side's median time per call:

1. batch Fisher ÷ plain: ``estimate_importance(granularity="batch")`` samples/s over a plain
   ``model.zero_grad()`` + ``loss_fn(model, b).backward()`` loop on the same batches. Goal ≥ 0.9.
2. per-sample ÷ batch: ``estimate_importance(granularity="sample")`` (layer-wise hooks) samples/s
   over the batch Fisher's on the same batches. Goal ≥ 0.3 on the 21M MLP.

For reference, the per-sample path through ``torch.func`` vmap for every parameter
(``sample_method="vmap"``, what "sample" did before the hooks) is timed once on a few samples.

Models: ``mlp-gaussian`` (the built-in policy, 94k parameters, its own loss and batches),
``mlp-21m`` (ReLU MLP 256 → 6 × 2048 → 32, MSE) and, without ``--quick``, ``stack-100m`` (12
pre-LayerNorm residual blocks, GELU, 101M parameters); batches of 64. Threads: ``--threads``
(default 1: on a shared 2-core machine a 2-thread kernel waits for descheduled workers).

    python benchmarks/bench_importance.py --quick                # built-in policy and the 21M MLP
    python benchmarks/bench_importance.py --quick --write-docs   # also write docs/benchmarks-sambar.md's section
    python benchmarks/bench_importance.py --from-results docs/bench_importance_batch.json --write-docs   # re-render
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import cpu_model, loadavg, write_section  # noqa: E402
from bench_sambar import BATCH, build, n_params  # noqa: E402

from sambar_artifacts.importance import estimate_importance  # noqa: E402

DOC_PATH = ROOT / "docs" / "benchmarks-sambar.md"
SECTION = "## Importance throughput"


# A round is as many back-to-back calls of each side, alternating A B B A ..., as last about this
# long: the machine's speed drifts by 10 % and more over a few seconds, and a round of one call
# each (70 ms on the built-in policy) measured that drift as much as the code.
ROUND_SECONDS = 1.0


def rounds(fa, fb, n: int) -> tuple[list[float], list[float], list[float], list[float], int]:
    """Wall and CPU seconds per call of fa and fb in each of ``n`` rounds; a warm-up call of each first.

    Each round makes ``calls`` calls of each side, alternating (A B, B A, ...), with ``calls``
    chosen from the warm-up so that a round lasts about ROUND_SECONDS; a round's figure for a
    side is its calls' mean. CPU time (this process, all threads) is the steadier figure on a
    shared machine: it does not count the time the process waits for a core, only (mostly)
    what the work itself costs. Also returns ``calls``.
    """
    t0 = time.perf_counter()
    fa()
    fb()
    calls = max(1, round(ROUND_SECONDS / max(1e-6, time.perf_counter() - t0)))
    ta, tb, ca, cb = [], [], [], []
    for r in range(n):
        sums = {"a": [0.0, 0.0], "b": [0.0, 0.0]}
        for i in range(calls):
            for side in ("a", "b") if (r + i) % 2 == 0 else ("b", "a"):
                c0 = time.process_time()
                t0 = time.perf_counter()
                (fa if side == "a" else fb)()
                sums[side][0] += time.perf_counter() - t0
                sums[side][1] += time.process_time() - c0
        for side, wall, cpu in (("a", ta, ca), ("b", tb, cb)):
            wall.append(sums[side][0] / calls)
            cpu.append(sums[side][1] / calls)
    return ta, tb, ca, cb, calls


def ratio_stats(t_base: list[float], t_ours: list[float]) -> dict:
    """Throughput ratio ours/base per round (= t_base / t_ours): min, median, and the ratio of the medians."""
    rs = [a / b for a, b in zip(t_base, t_ours)]
    return {"min": min(rs), "median": statistics.median(rs), "max": max(rs), "of_medians": statistics.median(t_base) / statistics.median(t_ours),
            "base_s": statistics.median(t_base), "ours_s": statistics.median(t_ours), "n": len(rs)}


def bench(name: str, n_batches: int, n_rounds: int, vmap_samples: int) -> dict:
    model, loss_fn, make_batch = build(name)
    model.train()
    rng = np.random.default_rng(0)
    batches = [make_batch(rng) for _ in range(n_batches)]
    samples = n_batches * BATCH

    def plain() -> None:
        for b in batches:
            model.zero_grad(set_to_none=True)
            loss_fn(model, b).backward()
        model.zero_grad(set_to_none=True)

    def batch_fisher() -> None:
        estimate_importance(model, loss_fn, batches, granularity="batch")

    def sample_fisher() -> None:
        estimate_importance(model, loss_fn, batches, granularity="sample")

    out = {"model": name, "params": n_params(model), "batches": n_batches, "samples": samples}
    ta, tb, ca, cb, out["calls_per_round"] = rounds(plain, batch_fisher, n_rounds)
    out["batch_vs_plain"], out["batch_vs_plain_cpu"], out["batch_vs_plain_rounds"] = ratio_stats(ta, tb), ratio_stats(ca, cb), [ta, tb]
    # The noise floor: the same plain loop against itself, interleaved the same way. Its minimum
    # is how far below 1 a ratio of two equal costs falls on this machine by chance.
    ta, tb, ca, cb, _ = rounds(plain, plain, n_rounds)
    out["plain_vs_plain"], out["plain_vs_plain_cpu"] = ratio_stats(ta, tb), ratio_stats(ca, cb)
    ta, tb, ca, cb, _ = rounds(batch_fisher, sample_fisher, n_rounds)
    out["sample_vs_batch"], out["sample_vs_batch_cpu"], out["sample_vs_batch_rounds"] = ratio_stats(ta, tb), ratio_stats(ca, cb), [ta, tb]
    # Exactness on these batches: the hooks against vmap, on the first few samples.
    few = [{k: v[:vmap_samples] for k, v in batches[0].items()}] if isinstance(batches[0], dict) else [batches[0][:vmap_samples]]
    t0 = time.perf_counter()
    ref = estimate_importance(model, loss_fn, few, granularity="sample", sample_method="vmap")
    out["vmap_sps"] = vmap_samples / (time.perf_counter() - t0)
    hooks = estimate_importance(model, loss_fn, few, granularity="sample")
    out["hooks_vs_vmap_rel"] = max(float((hooks[k] - ref[k]).abs().max() / ref[k].abs().max().clamp_min(1e-30)) for k in ref)
    out["vmap_samples"] = vmap_samples
    out["batch_sps"] = samples / out["batch_vs_plain"]["ours_s"]
    out["plain_sps"] = samples / out["batch_vs_plain"]["base_s"]
    out["sample_sps"] = samples / out["sample_vs_batch"]["ours_s"]
    return out


def _ratio_pairs(L: list[str], models: list[dict], label_a: str, key_a: str, label_b: str, key_b: str) -> None:
    """A table of two ratios per model, each as min / median."""
    L.append(f"| model | {label_a}, min / median | {label_b}, min / median |")
    L.append("|---|---:|---:|")
    for r in models:
        a, b = r[key_a], r[key_b]
        L.append(f"| {r['model']} | {a['min']:.2f} / {a['median']:.2f} | {b['min']:.2f} / {b['median']:.2f} |")
    L.append("")


def render(res: dict) -> str:
    L = []
    L.append(f"`{res['cmd']}`, {res['date']}, {res['wall_s']:.0f} s. Machine: {res['nproc']} CPUs ({res['cpu']}), Linux {res['linux']}; "
             f"Python {res['python']}, torch {res['torch']}, {res['threads']} intra-op thread(s). Load average {res['load_start']} at the start "
             f"and {res['load_end']} at the end (the machine is shared by other jobs). Each ratio's two sides were timed back to back in one "
             f"process, interleaved, {res['rounds']} rounds after a warm-up call of each; a round is as many calls of each side, alternating "
             f"(A B, B A, ...), as last about {res.get('round_seconds', 1.0):g} s ("
             + ", ".join(f"{r['model']}: {r.get('calls_per_round', 1)} calls of each side" for r in res["models"])
             + " for batch ÷ plain), and a side's figure for the round is its calls' mean; a ratio is the minimum / the median "
             "of the per-round throughput ratios (the goal is judged on the minimum); times are the medians of the rounds, per call.")
    L.append("")
    L.append("| model | params | batches of 64 | plain fwd+bwd | batch Fisher | batch ÷ plain, min / median | goal ≥ 0.9 | per-sample Fisher (hooks) | per-sample ÷ batch, min / median | goal ≥ 0.3 (21M) |")
    L.append("|---|---:|---:|---:|---:|---:|---|---:|---:|---|")
    for r in res["models"]:
        bp, sb = r["batch_vs_plain"], r["sample_vs_batch"]
        g1 = "met" if bp["min"] >= 0.9 else "**missed**"
        g2 = ("met" if sb["min"] >= 0.3 else "**missed**") if r["model"] == "mlp-21m" else ""
        L.append(f"| {r['model']} | {r['params'] / 1e6:.2f}M | {r['batches']} | {r['plain_sps']:.0f} samples/s | {r['batch_sps']:.0f} samples/s | "
                 f"{bp['min']:.2f} / {bp['median']:.2f} | {g1} | {r['sample_sps']:.0f} samples/s | {sb['min']:.2f} / {sb['median']:.2f} | {g2} |")
    L.append("")
    L.append("The same ratios in CPU time (this process's user + system seconds per round, which leave out the time spent waiting "
             "for a core on this shared machine):")
    L.append("")
    _ratio_pairs(L, res["models"], "batch ÷ plain, CPU time", "batch_vs_plain_cpu", "per-sample ÷ batch, CPU time", "sample_vs_batch_cpu")
    if all("batch_vs_plain_rounds" in r and "sample_vs_batch_rounds" in r for r in res["models"]):
        L.append("Each side's fastest round against the other's (the least disturbed estimate of what each costs, as `timeit` "
                 "reports; for information, the goal is judged on the minimum of the per-round ratios above):")
        L.append("")
        L.append("| model | batch ÷ plain, fastest rounds | per-sample ÷ batch, fastest rounds |")
        L.append("|---|---:|---:|")
        for r in res["models"]:
            (pa, pb), (sa, sb) = r["batch_vs_plain_rounds"], r["sample_vs_batch_rounds"]
            L.append(f"| {r['model']} | {min(pa) / min(pb):.2f} | {min(sa) / min(sb):.2f} |")
        L.append("")
    if all("plain_vs_plain" in r for r in res["models"]):
        L.append("The noise floor: the plain loop timed against itself, interleaved the same way (two equal costs; a minimum "
                 "below 1 is chance):")
        L.append("")
        _ratio_pairs(L, res["models"], "plain ÷ plain, wall", "plain_vs_plain", "plain ÷ plain, CPU time", "plain_vs_plain_cpu")
    L.append("| model | per-sample through vmap for every parameter (before the hooks; timed once) | hooks vs vmap, max relative difference |")
    L.append("|---|---:|---:|")
    for r in res["models"]:
        L.append(f"| {r['model']} | {r['vmap_sps']:.1f} samples/s ({r['vmap_samples']} samples) | {r['hooks_vs_vmap_rel']:.1e} |")
    L.append("")
    L.append("How it works and how to read it:")
    L.append("")
    for note in NOTES:
        L.append(f"- {note}")
    L.append("")
    L.append("Per-round seconds (base / ours): " + "; ".join(
        f"{r['model']} plain {_fmt(r['batch_vs_plain_rounds'][0])} vs batch {_fmt(r['batch_vs_plain_rounds'][1])}, "
        f"batch {_fmt(r['sample_vs_batch_rounds'][0])} vs sample {_fmt(r['sample_vs_batch_rounds'][1])}" for r in res["models"] if "batch_vs_plain_rounds" in r) + ".")
    return "\n".join(L) + "\n"


def _fmt(xs: list[float]) -> str:
    return "/".join(f"{x:.3f}" for x in xs)


NOTES = [
    "**Batch Fisher.** One backward per batch (`torch.autograd.grad`, so the caller's `.grad` is left alone). Linear layers "
    "with more than 256K weights are hooked (`LayerwiseSquares.accumulate_batch`): backward computes only their input "
    "gradients, and their weight gradient G = δᵀa is built 1 MiB of rows at a time and squared while the block is in "
    "cache, so G never goes through memory. The inputs and output gradients of those layers (when the input was computed "
    "in the forward, never the caller's batch tensors) are kept for up to 32 MB of batches; then each 1 MiB block of a "
    "weight's float32 accumulator stays in cache while every kept batch's square is added to it, so the accumulator is "
    "read and written once per several batches instead of once per batch, with bitwise the same sums (each element gets "
    "the same additions in the same order; a test checks equality). Other parameters' gradients come from the same "
    "backward, squared in one `torch._foreach_addcmul_`; a model with only small layers (the built-in policy) skips the "
    "hooks. The accumulators start uninitialised and the first square is written, not added (no zeroing pass); at the "
    "end each 1 MiB chunk is divided by N_B and its max taken while in cache (the finiteness check, one pass, where a "
    "max pass and a division pass were two). The loss is checked every 32 batches in one go, not per batch (on a GPU a "
    "per-batch check is a sync per batch). What remains beyond plain fwd+bwd: fixed costs per call (the accumulators' "
    "first-touch page faults and the final pass), which N_B batches share (measured at N_B = 50, the CLI's default), "
    "and on the built-in policy the per-batch `_foreach_addcmul_` itself: 8 small tensors, 8 kernel launches, about "
    "50 µs of a 1.15 ms batch (quiet machine; 76-104 µs of 3 ms under load). Fewer, larger kernels did not help there: "
    "concatenating the gradients into one flat buffer for a single `addcmul_` measured 92 µs a batch against 55 µs for the "
    "foreach call (190-230 against 76-104 under load), and squaring in per-parameter backward hooks cost more than the foreach.",
    "**Reading the minimum.** A side's own rounds range widely on this 2-core VM even when it is otherwise idle "
    "(per-round seconds below), so the minimum of the per-round ratios measures chance as much as the code: the "
    "noise-floor table gives the minimum of the same loop against itself. Rounds of one call each (70 ms on the built-in "
    "policy, as before this run's script) gave a floor of 0.73-0.77 there; rounds of about a second, alternating calls, "
    "0.93-0.97. The 21M model's calls take 5-6 s each, one per side per round, and its floor stays near 0.9. A goal of "
    "≥ 0.9 on the minimum can only be read as met when the floor is well above 0.9. What the batch Fisher costs beyond "
    "the plain loop on the built-in policy, in one process over 40 alternations of each (sums): "
    "`torch.autograd.grad` alone is 3.5-5 % faster than `zero_grad` + `.backward()`, the squares (`_foreach_addcmul_`, "
    "50 µs a batch) cost about as much, and `estimate_importance` as a whole measured 0.96-0.97 of the plain loop.",
    "**Per-sample Fisher.** One forward and one backward of the whole batch (`sambar_artifacts/_persample.py`): forward hooks "
    "keep each Linear / Conv1d / Conv2d / Embedding / LayerNorm / GroupNorm call's input and output, and `torch.autograd.grad` "
    "of the loss with respect to those outputs gives each sample's output gradient δᵢ (weight gradients are not computed). "
    "For a Linear layer on 2-D inputs Σᵢ gᵢ² = (δ²)ᵀ (a²) is one matmul the size of the layer's weight-gradient matmul, "
    "so per-sample costs about one plain backward plus a forward; with a sequence dimension (and for convolutions) "
    "per-sample gradients are materialised for a chunk of samples at a time (256 MB). Parameters outside those layers, or "
    "in layers whose parameters the graph also uses elsewhere (tied weights, `nn.MultiheadAttention`'s `out_proj`), go "
    "through `torch.func` vmap over the samples for those parameters only. The finiteness check runs once, on the sums.",
    "**Exactness.** The hooks compute the same sums as vmap over single samples, in a different order: the last table's "
    "differences are float32 rounding (the test suite checks ≤ 1e-5 relative on every layer type).",
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="skip the 100M model")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batches", type=int, default=50,
                    help="N_B, batches per importance estimate (default 50, the CLI's --fisher-batches default; the 100M model gets a tenth)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--write-docs", action="store_true")
    ap.add_argument("--from-results", type=Path, help="render a --json file of an earlier run instead of measuring")
    args = ap.parse_args()
    if args.from_results:
        text = render(json.loads(args.from_results.read_text()))
        print(SECTION + "\n\n" + text)
        if args.write_docs:
            write_section(DOC_PATH, SECTION, text)
        return
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    res = {"date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "load_start": loadavg(), "cpu": cpu_model(),
           "nproc": os.cpu_count(), "linux": platform.release(), "python": platform.python_version(), "torch": torch.__version__,
           "threads": args.threads, "rounds": args.rounds, "round_seconds": ROUND_SECONDS,
           "cmd": "python benchmarks/bench_importance.py" + (" --quick" if args.quick else "") + (f" --rounds {args.rounds}" if args.rounds != 7 else "")
           + (f" --threads {args.threads}" if args.threads != 1 else "") + (f" --batches {args.batches}" if args.batches != 50 else ""), "models": []}
    nb = args.batches
    plan = [("mlp-gaussian", nb, 16), ("mlp-21m", nb, 4)] + ([] if args.quick else [("stack-100m", max(2, nb // 10), 2)])
    for name, nb, vs in plan:
        print(f"[{time.strftime('%H:%M:%S')}] {name}", file=sys.stderr, flush=True)
        r = bench(name, nb, args.rounds, vs)
        res["models"].append(r)
        bp, sb = r["batch_vs_plain"], r["sample_vs_batch"]
        print(f"  batch/plain min {bp['min']:.2f} median {bp['median']:.2f} (cpu {r['batch_vs_plain_cpu']['min']:.2f}/{r['batch_vs_plain_cpu']['median']:.2f}); "
              f"sample/batch min {sb['min']:.2f} median {sb['median']:.2f} (cpu {r['sample_vs_batch_cpu']['min']:.2f}/{r['sample_vs_batch_cpu']['median']:.2f}); "
              f"hooks vs vmap {r['hooks_vs_vmap_rel']:.1e}", file=sys.stderr, flush=True)
    res["load_end"] = loadavg()
    res["wall_s"] = time.perf_counter() - t0
    text = render(res)
    print(SECTION + "\n\n" + text)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    if args.write_docs:
        write_section(DOC_PATH, SECTION, text)


if __name__ == "__main__":
    main()
