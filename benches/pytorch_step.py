"""Times one T-Graph training step in PyTorch on the CPU (the baseline of tgraph's README ratio).

The step is what tgraph runs: forward of the head on every pair row of a batch, the L1 loss
(``mean`` reduction, docs/spec.md §4), backward including the gradient with respect to the features
(they require grad, as when the head sits on a backbone), and one ``torch.optim.AdamW`` step
on all parameters. fp32, official sizes D = 2096, H1 = 1024, H2 = 512, uniform n.

Two forward paths:

* naive: pair rows ``x = [F[a] ; F[b]]`` built with ``index_select`` + ``cat``, then the MLP;
* factorised (docs/spec.md §3): with ``embed_feature.weight = [W_a | W_b]``, ``A = F W_a^T`` and
  ``Bm = F W_b^T`` once per camera, pair row ``e = A[a] + Bm[b] + bias``, then the rest of
  the MLP (autograd turns the gathers into scatter-adds).

pair-t has two rows per pair (both orientations, ``+ e3``), relative-t one.

FLOP count of one step (every matmul of the forward, of dX and of dW, 2·M·N·K each, so
3 × the forward matmuls; elementwise work, gathers, the loss and AdamW are not counted).
With C = B·n cameras, P = n(n-1)/2, R = B·P (relative-t) or 2·B·P (pair-t) rows:

    rest       = 6 · R · (H1·H1 + H1·H2 + 2·H2·H2 + H2·3)
    naive      = 6 · R · (2D)·H1 + rest
    factorised = 6 · 2 · C · D·H1 + rest          (the two per-camera projections)

Efficiency = FLOP / time / sgemm peak, the peak measured in the same run as the best of a few
2048×2048×2048 fp32 matmuls on the same threads (before and after the steps, the better kept).

Usage::

    python benches/pytorch_step.py [--threads 2] [--json OUT.json] [--quick]

``--quick`` runs only (B, n) = (22, 8) pair-t, both paths, with fewer repetitions.

``--serve`` (used by ``tgraph bench --pytorch``, which interleaves these steps with its own so
that both are measured under the same load): prints ``ready``, then reads one request per
line from stdin, ``step REPR B N naive|factorised`` (answered with the milliseconds of one
timed step, the configuration built and warmed up on first use) or ``peak`` (the GFLOP/s of
one 2048³ sgemm), until end of input.
Requirements: a CPU build of PyTorch >= 2.0 with the ``safetensors`` and ``numpy`` packages.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from typing import Dict, List

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "scripts"))

from tgraph_reference import TGraphHead, row_indices, row_weights  # noqa: E402

D, H1, H2 = 2096, 1024, 512
SHAPES = [(22, 8), (22, 4), (8, 8)]


def step_flop(repr_: str, b: int, n: int, factorized: bool, d: int = D, h1: int = H1, h2: int = H2) -> int:
    """Matmul FLOP of one step (forward + dX + dW), as in the module docstring."""
    pairs = b * n * (n - 1) // 2
    rows = pairs * (2 if repr_ == "pair-t" else 1)
    rest = 6 * rows * (h1 * h1 + h1 * h2 + 2 * h2 * h2 + h2 * 3)
    first = 6 * 2 * (b * n) * d * h1 if factorized else 6 * rows * (2 * d) * h1
    return first + rest


def sgemm_peak(size: int, repeats: int) -> float:
    """Best GFLOP/s of size×size×size fp32 matmuls."""
    x = torch.randn(size, size)
    y = torch.randn(size, size)
    torch.mm(x, y)  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(x, y)
        best = min(best, time.perf_counter() - t0)
    return 2.0 * size ** 3 / best / 1e9


def make_optimizer(params, impl: str) -> torch.optim.AdamW:
    kwargs = {}
    if impl == "foreach":
        kwargs["foreach"] = True
    elif impl == "fused":
        kwargs["fused"] = True
    elif impl == "loop":
        kwargs["foreach"] = False
    return torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.01, **kwargs)


def make_step(repr_: str, b: int, n: int, factorized: bool, adamw: str):
    """The step of one configuration (a closure returning the loss) and its row count."""
    torch.manual_seed(0)
    head = TGraphHead(D, H1, H2)
    offsets = [s * n for s in range(b + 1)]
    ia, ib = row_indices(offsets, repr_)
    rows = ia.numel()
    features = torch.randn(b * n, D).requires_grad_(True)
    targets = torch.rand(rows, 3) * 2 - 1
    mask = torch.ones(rows)
    weights = (row_weights(offsets, repr_, "mean") * mask).unsqueeze(1)  # k_s / (3 r_s B) per row
    e3 = torch.tensor([0.0, 0.0, 1.0]) if repr_ == "pair-t" else None
    opt = make_optimizer(head.parameters(), adamw)
    emb = head.embed_feature

    def step() -> float:
        opt.zero_grad(set_to_none=True)
        features.grad = None
        if factorized:
            proj_a = features @ emb.weight[:, :D].t()
            proj_b = features @ emb.weight[:, D:].t()
            e = proj_a.index_select(0, ia) + proj_b.index_select(0, ib) + emb.bias
            pred = head.forward_from_embedding(e)
        else:
            x = torch.cat([features.index_select(0, ia), features.index_select(0, ib)], dim=1)
            pred = head(x)
        if e3 is not None:
            pred = pred + e3
        loss = ((pred - targets).abs() * weights).sum()
        loss.backward()
        opt.step()
        return loss.item()

    return step, rows


def bench_one(repr_: str, b: int, n: int, factorized: bool, warmup: int, iters: int,
              adamw: str) -> Dict[str, object]:
    step, rows = make_step(repr_, b, n, factorized, adamw)
    losses = [step() for _ in range(warmup)]
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        losses.append(step())
        times.append(time.perf_counter() - t0)
    # The fastest step, like `tgraph bench`: other load on a shared machine only adds time.
    ms = min(times) * 1e3
    flop = step_flop(repr_, b, n, factorized)
    return {"repr": repr_, "B": b, "n": n, "factorized": factorized, "ms": ms,
            "gflops": flop / (ms * 1e-3) / 1e9, "rows": rows, "gflop_per_step": flop / 1e9,
            "ms_median": statistics.median(times) * 1e3, "losses": losses}


def serve(adamw: str) -> int:
    """The request loop of ``--serve`` (see the module docstring)."""
    steps = {}
    x = torch.randn(2048, 2048)
    y = torch.randn(2048, 2048)
    torch.mm(x, y)
    print("ready", flush=True)
    for line in sys.stdin:
        words = line.split()
        if words == ["peak"]:
            t0 = time.perf_counter()
            torch.mm(x, y)
            print(f"{2.0 * 2048 ** 3 / (time.perf_counter() - t0) / 1e9:.6f}", flush=True)
        elif len(words) == 5 and words[0] == "step" and words[4] in ("naive", "factorised"):
            key = (words[1], int(words[2]), int(words[3]), words[4] == "factorised")
            if key not in steps:
                steps[key] = make_step(*key, adamw)[0]
                for _ in range(2):
                    steps[key]()
            t0 = time.perf_counter()
            steps[key]()
            print(f"{(time.perf_counter() - t0) * 1e3:.6f}", flush=True)
        else:
            print(f"error: unknown request {line.strip()!r}", flush=True)
            return 1
    return 0


def main(argv: List[str] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (2)")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--quick", action="store_true", help="only (22, 8) pair-t, both paths, fewer repetitions")
    parser.add_argument("--warmup", type=int, help="warm-up steps (3)")
    parser.add_argument("--iters", type=int, help="timed steps (15; 5 with --quick)")
    parser.add_argument("--adamw", choices=("default", "loop", "foreach", "fused"), default="default",
                        help="torch AdamW implementation (default: what torch picks on the CPU)")
    parser.add_argument("--serve", action="store_true",
                        help="answer step/peak requests on stdin (for tgraph bench --pytorch)")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    if args.serve:
        return serve(args.adamw)
    warmup = args.warmup if args.warmup is not None else 3
    iters = args.iters if args.iters is not None else (5 if args.quick else 15)
    if warmup < 1 or iters < 1:
        parser.error("--warmup and --iters must be at least 1")

    peak_reps = 3 if args.quick else 5
    peak_before = sgemm_peak(2048, peak_reps)
    print(f"torch {torch.__version__}, {args.threads} threads, sgemm {peak_before:.1f} GFLOP/s "
          f"(2048^3 fp32), AdamW {args.adamw}; warm-up {warmup}, fastest of {iters}")
    configs = ([("pair-t", 22, 8)] if args.quick
               else [(r, b, n) for r in ("pair-t", "relative-t") for b, n in SHAPES])
    results = []
    print(f"{'repr':10} {'B':>3} {'n':>2} {'path':10} {'rows':>5} {'GFLOP':>7} {'ms':>9} {'GFLOP/s':>8}")
    for repr_, b, n in configs:
        pair = []
        for factorized in (False, True):
            r = bench_one(repr_, b, n, factorized, warmup, iters, args.adamw)
            pair.append(r.pop("losses"))
            results.append(r)
            print(f"{repr_:10} {b:3} {n:2} {'factorised' if factorized else 'naive':10} {r['rows']:5} "
                  f"{r['gflop_per_step']:7.2f} {r['ms']:9.2f} {r['gflops']:8.1f}")
        # Same seed, same batch: before any update both paths compute the same loss (up to
        # float32 rounding). Later losses are not compared: AdamW's first steps move each
        # weight by about lr·sign(g), so rounding-level gradient differences grow.
        gap = abs(pair[0][0] - pair[1][0]) / abs(pair[1][0])
        if gap > 1e-5:
            print(f"error: naive and factorised first losses differ by {gap:.2e} relative", file=sys.stderr)
            return 1
    # The peak is measured before and after the steps and the better one kept, so that a
    # moment of contention on a shared machine does not deflate it.
    peak_after = sgemm_peak(2048, peak_reps)
    peak = max(peak_before, peak_after)
    print(f"sgemm peak {peak:.1f} GFLOP/s (before {peak_before:.1f}, after {peak_after:.1f}); efficiency:")
    for r in results:
        r["efficiency"] = r["gflops"] / peak
        print(f"  {r['repr']:10} {r['B']:3} {r['n']:2} {'factorised' if r['factorized'] else 'naive':10} "
              f"{r['efficiency']:6.1%}")
    report = {"torch": torch.__version__, "threads": args.threads, "sgemm_peak_gflops": peak,
              "sgemm_samples_gflops": [peak_before, peak_after],
              "adamw": args.adamw, "warmup": warmup, "iters": iters, "steps": results}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
            f.write("\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
