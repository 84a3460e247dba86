"""TIES-merging: trim, elect a sign, disjoint mean."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from ...params import Param
from ..stream import chunk_runs, map_threads
from .base import MergeMethod, TensorJob
from .registry import METHODS

def _top_bucket(hist: torch.Tensor, k: int) -> tuple[int, int]:
    """The highest bucket ``h`` with at least ``k`` values at or above it, and how many of the
    k largest values fall inside it."""
    at_or_above = hist.numpy()[::-1].cumsum()[::-1]  # [h] = count of values in buckets >= h
    h = int((at_or_above >= k).nonzero()[0].max())
    above = int(at_or_above[h + 1]) if h + 1 < len(at_or_above) else 0
    return h, k - above


def _taus_and_bits(job: TensorJob, rows: slice | None, keep: list[torch.Tensor] | None) -> list[torch.Tensor]:
    """|θⱼ − θ_base| of chunk ``rows`` for every input j, as int32 bit patterns (the base read
    once); with ``keep``, θⱼ − θ_base is also left in ``keep[j][rows]``."""
    base = job.read_base_into(rows, job.buffer(0, rows))
    n = len(job.inputs)
    if keep is None:
        return [job.read_input_into(j, rows, job.buffer(1 + j, rows)).sub_(base).abs_().reshape(-1).view(torch.int32) for j in range(n)]
    return [
        torch.abs(job.read_input_into(j, rows, keep[j] if rows is None else keep[j][rows]).sub_(base), out=job.buffer(1 + j, rows)).reshape(-1).view(torch.int32)
        for j in range(n)
    ]


def _kept_bits(job: TensorJob, rows: slice | None, keep: list[torch.Tensor]) -> list[torch.Tensor]:
    """|τⱼ| of chunk ``rows`` from the kept task vectors, as int32 bit patterns."""
    return [torch.abs(t if rows is None else t[rows], out=job.buffer(1 + j, rows)).reshape(-1).view(torch.int32) for j, t in enumerate(keep)]


def _count(job: TensorJob, runs: list[list[slice | None]], bins: int, bits: Any, index: Any) -> list[torch.Tensor]:
    """Per input j, the histogram over the tensor of ``index(j, bits_j, scratch)`` into ``bins``
    bins, ``bits(rows)`` giving every input's bit patterns of a chunk; each run of chunks is
    counted on a worker thread of its own, the runs' counts then summed."""
    n = len(job.inputs)

    def run_counts(run: list[slice | None]) -> list[torch.Tensor]:
        hist = [torch.zeros(bins, dtype=torch.int64) for _ in range(n)]
        for rows in run:
            top = job.buffer(n + 1, rows, torch.int32).reshape(-1)
            for j, b in enumerate(bits(rows)):
                hist[j] += torch.bincount(index(j, b, top), minlength=bins)[:bins]
        return hist

    parts = map_threads(run_counts, runs)
    return [sum((p[j] for p in parts[1:]), parts[0][j]) for j in range(n)]


def _kth_largest(job: TensorJob, k: int, keep: list[torch.Tensor] | None = None) -> list[float]:
    """Exact k-th largest |θⱼ − θ_base| of a tensor for every input j, in two counting passes.

    Non-negative float32 values sort like their bit patterns, so a histogram of the top 16 bits
    finds the bucket holding the k-th value and a second one over the low 16 bits inside that
    bucket finds the value itself; memory stays at a few chunks whatever the tensor size, and
    the base is read once per chunk for all inputs. The chunks are split into contiguous runs
    counted side by side on the merge's worker threads (torch and ``preadv`` release the GIL).
    With ``keep`` (one float32 tensor per input, shaped like the tensor) the first pass leaves
    the task vectors there and the second counts them without reading the inputs again.
    """
    runs = chunk_runs(job.chunks())
    high = _count(job, runs, 1 << 15, lambda rows: _taus_and_bits(job, rows, keep),
                  lambda j, b, top: torch.bitwise_right_shift(b, 16, out=top))
    buckets = [_top_bucket(h, k) for h in high]
    edges = [(hi << 16) - 1 for hi, _ in buckets]
    # The low 16 bits of the values in bucket hi, as bins 1..65536 of b clamped to
    # [lo − 1, lo + 65536] minus lo − 1 (the ends gather the values below and above the
    # bucket): no boolean-mask selection, which costs more than the bins it saves.
    low = _count(
        job, runs, (1 << 16) + 2,
        (lambda rows: _taus_and_bits(job, rows, None)) if keep is None else (lambda rows: _kept_bits(job, rows, keep)),
        lambda j, b, top: torch.clamp(b, edges[j], min(edges[j] + (1 << 16) + 1, (1 << 31) - 1), out=top).sub_(edges[j]),
    )
    out = []
    for lo, (hi, k_in) in zip(low, buckets):
        lo_bucket, _ = _top_bucket(lo[1 : (1 << 16) + 1], k_in)
        out.append(float(torch.tensor([(hi << 16) | lo_bucket], dtype=torch.int32).view(torch.float32)))
    return out


@dataclass
class _State:
    thresholds: list[float]  # keep |τⱼ| >= thresholds[j]
    taus: list[torch.Tensor] | None = None  # θⱼ − θ_base of the whole tensor, when prepare kept them


@METHODS.register()
class Ties(MergeMethod):
    """TIES-merging: trim task vectors to their top-``density`` magnitudes, elect a sign per
    element by the sum, and average the entries that agree with it (disjoint mean)."""

    name = "ties"
    parallel_chunks = True
    needs_base = True
    min_inputs = 1
    params = {
        "density": Param(0.2, "fraction of each task vector kept (by magnitude)", gt=0.0, le=1.0),
        "lambda": Param(1.0, "scale of the merged task vector"),
    }
    formula = "τ̂ⱼ = top-k(θⱼ − θ_base); γ = sign Σ τ̂ⱼ; θ = θ_base + λ mean{τ̂ⱼ : sign τ̂ⱼ = γ}"

    def prepare(self, job: TensorJob) -> Any:
        density = float(job.param("density"))  # type: ignore[arg-type]
        n = job.info.numel
        k = int(round(density * n))
        if density >= 1.0 or n == 0:
            return _State([0.0] * len(job.inputs))
        if k == 0:
            return _State([math.inf] * len(job.inputs))
        # Keep |τ| >= the k-th largest value (ties at the threshold are all kept). Where the
        # budget allows, the counting pass keeps the task vectors for the second pass and for
        # combine_into, which then read no input again.
        keep = None
        if job.keep is not None and len(job.inputs) * 4 * n <= job.keep_bytes:
            keep = [job.keep(job.info.shape, torch.float32) for _ in job.inputs]
        return _State(_kth_largest(job, k, keep), keep)

    def combine(self, job, rows, xs, base, state):
        lam = float(job.param("lambda"))  # type: ignore[arg-type]
        taus = []
        for x, thr in zip(xs, state.thresholds):
            tau = x.sub_(base)
            if thr > 0:
                tau.mul_(tau.abs().ge(thr).to(torch.float32))  # below the threshold → ±0
            taus.append(tau)
        elected = torch.sign(sum(taus))
        num = torch.zeros_like(base)
        cnt = torch.zeros_like(base)
        for tau in taus:
            agree = (tau * elected > 0).to(torch.float32)  # nonzero and of the elected sign
            num.addcmul_(tau, agree)
            cnt.add_(agree)
        return base.add_(num.div_(cnt.clamp_min_(1.0)), alpha=lam)

    def combine_into(self, job, rows, state, out):
        # combine's operations in combine's order, on reused buffers and the output's memory.
        lam = float(job.param("lambda"))  # type: ignore[arg-type]
        n = len(job.inputs)
        base = job.read_base_into(rows, out)
        tmp = job.buffer(n + 1, rows)
        taus = []
        for j, thr in enumerate(state.thresholds):
            if state.taus is not None:  # kept by prepare: the same values, nothing read
                tau = state.taus[j] if rows is None else state.taus[j][rows]
            else:
                tau = job.read_input_into(j, rows, job.buffer(1 + j, rows)).sub_(base)
            if thr > 0:
                # A float 0/1 mask and a multiply: a bool mask and masked_fill_ took 15× as long
                # on CPU. Trimmed entries become ±0, which only ever meet "τ · sign > 0" (false)
                # and additions to nonzero or +0 sums, so the merge is bit for bit the same.
                tau.mul_(torch.ge(torch.abs(tau, out=tmp), thr, out=tmp))
            taus.append(tau)
        # sign(Σ τ̂): the sum's zeros may differ in sign from Python's sum(); sign(±0) only
        # meets "τ · sign > 0" below, which is false for both.
        elected = job.buffer(n + 2, rows)
        if n == 1:
            elected.copy_(taus[0])
        else:  # taus[0] + taus[1] in one kernel: the same sum as a copy and an add
            torch.add(taus[0], taus[1], out=elected)
        for tau in taus[2:]:
            elected.add_(tau)
        torch.sign(elected, out=elected)
        num = job.buffer(n + 3, rows).zero_()
        cnt = job.buffer(n + 4, rows).zero_()
        agree = job.buffer(n + 5, rows)
        for tau in taus:
            torch.gt(torch.mul(tau, elected, out=tmp), 0, out=agree)  # nonzero and of the elected sign, as 1.0 / 0.0
            num.addcmul_(tau, agree)
            cnt.add_(agree)
        base.add_(num.div_(cnt.clamp_min_(1.0)), alpha=lam)
