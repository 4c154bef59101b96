"""Times one T-Graph training step in PyTorch (the baseline of tgraph's README ratio).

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

Devices (``--device``, default ``cpu``): ``cpu`` is the baseline as it always was (2 threads,
fp32, a 2048³ sgemm peak). On ``cuda`` and ``mps`` everything lives on the device (head,
features, indices, targets, AdamW state); the fp32 rows run with TF32 off
(``torch.backends.cuda.matmul.allow_tf32 = False``, cuDNN too) and AdamW is the fused one
(``fused=True``). CUDA adds two more precisions, each its own row: ``tf32`` (TF32 matmuls
allowed) and ``bf16`` (forward and loss under ``torch.autocast(dtype=torch.bfloat16)``, fp32
master weights and AdamW). Every timed call is measured twice: wall clock (from before the
step to after its loss is on the host) and, on CUDA, device events around the step
(``torch.cuda.Event``); on the CPU the "events" are clock reads at the same points, so the
same code runs there. The yardstick of the same run: PyTorch's own sgemm (4096³ fp32, TF32
off, on a GPU) and a device copy of 1 GiB (256 MiB on the CPU), in GB/s read + written.

Usage::

    python benches/pytorch_step.py [--device cpu] [--threads 2] [--json OUT.json] [--quick]

``--quick`` runs only (B, n) = (22, 8) pair-t, both paths, with fewer repetitions.

``--serve`` (used by ``tgraph bench --pytorch``, which interleaves these steps with its own so
that both are measured under the same load): prints ``ready PRECISION...`` (the precisions
this device runs), then reads one request per line from stdin until end of input:

* ``step REPR B N naive|factorised [PRECISION]`` (``fp32`` if left out): one timed step, the
  configuration built and warmed up on first use;
* ``peak [PRECISION]``: one sgemm (2048³ on the CPU, 4096³ on a GPU), in GFLOP/s;
* ``copy``: one device copy, in GB/s (bytes read + written).

Each answer is one line, ``WALL EVENT``: the wall-clock figure and the device-event one
(milliseconds for a step, the rate for ``peak`` and ``copy``). A request that cannot be run
is answered ``error: ...`` and ends the server.

``--check-device`` prints ``ok DEVICE`` and exits 0 if the device can run, else one line
``error: ...`` and exits 2 (``tgraph bench --pytorch-device`` asks this before benchmarking).
Requirements: PyTorch >= 2.0 (a CUDA build for ``--device cuda``) with ``numpy``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import contextlib
from typing import Callable, Dict, List, Optional, Tuple

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "scripts"))

from tgraph_reference import TGraphHead, row_indices, row_weights  # noqa: E402

D, H1, H2 = 2096, 1024, 512
SHAPES = [(22, 8), (22, 4), (8, 8)]
DEVICES = ("cpu", "cuda", "mps")
PRECISIONS = ("fp32", "tf32", "bf16")


class DeviceError(Exception):
    """The requested device cannot run here (one line, for the user)."""


def check_device(device: str) -> torch.device:
    """The torch device for ``device``, or a ``DeviceError`` saying why it cannot run."""
    if device not in DEVICES:
        raise DeviceError(f"unknown device {device!r} (one of {', '.join(DEVICES)})")
    if device == "cuda" and not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a build without CUDA"
        raise DeviceError(f"--device cuda: torch.cuda.is_available() is False (torch {torch.__version__}, "
                          f"{build}); give a Python with a CUDA PyTorch and a visible NVIDIA GPU")
    if device == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
        raise DeviceError(f"--device mps: torch.backends.mps.is_available() is False (torch {torch.__version__})")
    return torch.device(device)


def precisions(device: str) -> Tuple[str, ...]:
    """The precisions timed on ``device``: fp32 everywhere; TF32 and bf16 autocast on CUDA."""
    return PRECISIONS if device == "cuda" else ("fp32",)


def set_tf32(allowed: bool) -> None:
    """TF32 for matmuls and cuDNN convolutions (both off for the fp32 rows)."""
    torch.backends.cuda.matmul.allow_tf32 = allowed
    torch.backends.cudnn.allow_tf32 = allowed


def check_precision(device: str, precision: str) -> None:
    if precision not in precisions(device):
        raise DeviceError(f"precision {precision!r} is not timed on {device} (only {', '.join(precisions(device))})")


@contextlib.contextmanager
def tf32_scope(precision: str):
    """TF32 allowed inside for ``tf32``, off otherwise; off again after."""
    set_tf32(precision == "tf32")
    try:
        yield
    finally:
        set_tf32(False)


def autocast(device: str, precision: str):
    """The forward's context: bf16 autocast for ``bf16`` (fp32 master weights), else nothing."""
    if precision == "bf16":
        return torch.autocast(device_type=device, dtype=torch.bfloat16)
    return contextlib.nullcontext()


class ClockEvent:
    """``torch.cuda.Event``'s interface on the host clock, for devices without events."""

    def __init__(self, enable_timing: bool = True):
        self.t = None

    def record(self) -> None:
        self.t = time.perf_counter()

    def synchronize(self) -> None:
        pass

    def elapsed_time(self, end: "ClockEvent") -> float:
        return (end.t - self.t) * 1e3


class Device:
    """What timing needs of a device: synchronisation and (device or clock) events."""

    def __init__(self, name: str):
        self.name = name
        self.torch = check_device(name)

    def synchronize(self) -> None:
        if self.name == "cuda":
            torch.cuda.synchronize()
        elif self.name == "mps":
            torch.mps.synchronize()

    def event(self):
        return torch.cuda.Event(enable_timing=True) if self.name == "cuda" else ClockEvent()

    @property
    def has_events(self) -> bool:
        return self.name == "cuda"

    def time(self, fn: Callable[[], object]) -> Tuple[float, float]:
        """(wall ms, event ms) of one call of ``fn``, the device idle before and after.

        The events bracket the work ``fn`` queues; a one-element tensor it returns (a step's
        loss) is then read on the host, inside the wall clock only, as tgraph's step reads
        its loss back.
        """
        self.synchronize()
        start, end = self.event(), self.event()
        t0 = time.perf_counter()
        start.record()
        out = fn()
        end.record()
        if torch.is_tensor(out) and out.numel() == 1:
            out.item()
        end.synchronize()
        self.synchronize()
        wall = (time.perf_counter() - t0) * 1e3
        return wall, start.elapsed_time(end)


def step_flop(repr_: str, b: int, n: int, factorized: bool, d: int = D, h1: int = H1, h2: int = H2) -> int:
    """Matmul FLOP of one step (forward + dX + dW), as in the module docstring."""
    pairs = b * n * (n - 1) // 2
    rows = pairs * (2 if repr_ == "pair-t" else 1)
    rest = 6 * rows * (h1 * h1 + h1 * h2 + 2 * h2 * h2 + h2 * 3)
    first = 6 * 2 * (b * n) * d * h1 if factorized else 6 * rows * (2 * d) * h1
    return first + rest


def sgemm_size(device: str) -> int:
    """The sgemm of the peak: 2048³ on the CPU (as before), 4096³ to fill a GPU."""
    return 2048 if device == "cpu" else 4096


class Yardstick:
    """PyTorch's own peak on the device: a large sgemm and a large copy."""

    def __init__(self, dev: Device, size: Optional[int] = None, copy_bytes: Optional[int] = None):
        self.dev = dev
        self.size = size or sgemm_size(dev.name)
        g = torch.Generator().manual_seed(1)
        self.x = torch.randn(self.size, self.size, generator=g).to(dev.torch)
        self.y = torch.randn(self.size, self.size, generator=g).to(dev.torch)
        self.copy_bytes = copy_bytes or ((256 << 20) if dev.name == "cpu" else (1 << 30))
        self.src = torch.ones(self.copy_bytes // 4, device=dev.torch)
        self.dst = torch.empty_like(self.src)
        for p in precisions(dev.name):
            self.sgemm(p)
        self.copy()

    def sgemm(self, precision: str = "fp32") -> Tuple[float, float]:
        """GFLOP/s of one size³ matmul (wall, event)."""
        check_precision(self.dev.name, precision)
        with tf32_scope(precision):
            wall, event = self.dev.time(lambda: torch.mm(self.x, self.y))
        flop = 2.0 * self.size ** 3
        return flop / (wall * 1e-3) / 1e9, flop / (event * 1e-3) / 1e9

    def copy(self) -> Tuple[float, float]:
        """GB/s (read + written) of one device copy (wall, event)."""
        wall, event = self.dev.time(lambda: self.dst.copy_(self.src))
        moved = 2.0 * self.copy_bytes
        return moved / (wall * 1e-3) / 1e9, moved / (event * 1e-3) / 1e9


def sgemm_peak(size: int, repeats: int) -> float:
    """Best GFLOP/s of size×size×size fp32 matmuls on the CPU."""
    x = torch.randn(size, size)
    y = torch.randn(size, size)
    torch.mm(x, y)  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(x, y)
        best = min(best, time.perf_counter() - t0)
    return 2.0 * size ** 3 / best / 1e9


def default_adamw(device: str) -> str:
    """AdamW as torch picks it on the CPU (as before); the fused kernel on a GPU."""
    return "default" if device == "cpu" else "fused"


def make_optimizer(params, impl: str) -> torch.optim.AdamW:
    kwargs = {}
    if impl == "foreach":
        kwargs["foreach"] = True
    elif impl == "fused":
        kwargs["fused"] = True
    elif impl == "loop":
        kwargs["foreach"] = False
    return torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.01, **kwargs)


def make_step(repr_: str, b: int, n: int, factorized: bool, adamw: str, device: str = "cpu",
              precision: str = "fp32"):
    """The step of one configuration (a closure returning the loss, a one-element tensor on
    the device: reading it waits for the step) and its row count.

    Everything the step touches is created on ``device`` before the first step: no
    host-to-device copy happens inside a timed step, only the loss comes back.
    """
    dev = check_device(device)
    check_precision(device, precision)
    torch.manual_seed(0)
    head = TGraphHead(D, H1, H2).to(dev)
    offsets = [s * n for s in range(b + 1)]
    ia, ib = (t.to(dev) for t in row_indices(offsets, repr_))
    rows = ia.numel()
    features = torch.randn(b * n, D).to(dev).requires_grad_(True)
    targets = (torch.rand(rows, 3) * 2 - 1).to(dev)
    mask = torch.ones(rows)
    weights = (row_weights(offsets, repr_, "mean") * mask).unsqueeze(1).to(dev)  # k_s / (3 r_s B) per row
    e3 = torch.tensor([0.0, 0.0, 1.0], device=dev) if repr_ == "pair-t" else None
    opt = make_optimizer(head.parameters(), adamw)
    emb = head.embed_feature

    def step() -> torch.Tensor:
        # TF32 (if allowed) for the backward's matmuls too; autocast for the forward only.
        with tf32_scope(precision):
            opt.zero_grad(set_to_none=True)
            features.grad = None
            with autocast(device, precision):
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
                loss = ((pred.float() - targets).abs() * weights).sum()
            loss.backward()
            opt.step()
            return loss.detach()

    return step, rows


def bench_one(repr_: str, b: int, n: int, factorized: bool, warmup: int, iters: int,
              adamw: str, device: str = "cpu", precision: str = "fp32") -> Dict[str, object]:
    dev = Device(device)
    step, rows = make_step(repr_, b, n, factorized, adamw, device, precision)
    losses = [step().item() for _ in range(warmup)]
    walls, events = [], []
    for _ in range(iters):
        out = []
        wall, event = dev.time(lambda: out.append(step()) or out[0])
        walls.append(wall)
        events.append(event)
        losses.append(out[0].item())
    # The fastest step, like `tgraph bench`: other load on a shared machine only adds time.
    ms = min(walls)
    flop = step_flop(repr_, b, n, factorized)
    out = {"repr": repr_, "B": b, "n": n, "factorized": factorized, "precision": precision, "ms": ms,
           "gflops": flop / (ms * 1e-3) / 1e9, "rows": rows, "gflop_per_step": flop / 1e9,
           "ms_median": statistics.median(walls), "losses": losses}
    if dev.has_events:
        out["event_ms"] = min(events)
        out["event_ms_median"] = statistics.median(events)
    return out


def answer(pair: Tuple[float, float]) -> str:
    return f"{pair[0]:.6f} {pair[1]:.6f}"


def serve(adamw: str, device: str, out=sys.stdout, inp=sys.stdin) -> int:
    """The request loop of ``--serve`` (see the module docstring)."""
    try:
        dev = Device(device)
        yard = Yardstick(dev)
    except DeviceError as e:
        print(f"error: {e}", file=out, flush=True)
        return 2
    steps = {}
    print("ready " + " ".join(precisions(device)), file=out, flush=True)
    for line in inp:
        words = line.split()
        try:
            if words and words[0] == "peak" and len(words) <= 2:
                print(answer(yard.sgemm(words[1] if len(words) == 2 else "fp32")), file=out, flush=True)
            elif words == ["copy"]:
                print(answer(yard.copy()), file=out, flush=True)
            elif len(words) in (5, 6) and words[0] == "step" and words[4] in ("naive", "factorised"):
                precision = words[5] if len(words) == 6 else "fp32"
                key = (words[1], int(words[2]), int(words[3]), words[4] == "factorised", precision)
                if key not in steps:
                    repr_, b, n, fact, prec = key
                    steps[key] = make_step(repr_, b, n, fact, adamw, device, prec)[0]
                    for _ in range(2):
                        steps[key]().item()
                print(answer(dev.time(steps[key])), file=out, flush=True)
            else:
                raise DeviceError(f"unknown request {line.strip()!r}")
        except (DeviceError, ValueError) as e:
            print(f"error: {e}", file=out, flush=True)
            return 1
    return 0


def main(argv: List[str] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", choices=DEVICES, default="cpu", help="where PyTorch runs (cpu)")
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (2)")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--quick", action="store_true", help="only (22, 8) pair-t, both paths, fewer repetitions")
    parser.add_argument("--warmup", type=int, help="warm-up steps (3)")
    parser.add_argument("--iters", type=int, help="timed steps (15; 5 with --quick)")
    parser.add_argument("--adamw", choices=("default", "loop", "foreach", "fused"),
                        help="torch AdamW implementation (default: what torch picks on the CPU, fused on a GPU)")
    parser.add_argument("--serve", action="store_true",
                        help="answer step/peak/copy requests on stdin (for tgraph bench --pytorch)")
    parser.add_argument("--check-device", action="store_true",
                        help="print 'ok DEVICE' and exit 0 if --device can run, else one error line, exit 2")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    set_tf32(False)
    adamw = args.adamw or default_adamw(args.device)
    if args.check_device:
        try:
            check_device(args.device)
        except DeviceError as e:
            print(f"error: {e}", flush=True)
            return 2
        print(f"ok {args.device}", flush=True)
        return 0
    if args.serve:
        return serve(adamw, args.device)
    try:
        dev = Device(args.device)
    except DeviceError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    warmup = args.warmup if args.warmup is not None else 3
    iters = args.iters if args.iters is not None else (5 if args.quick else 15)
    if warmup < 1 or iters < 1:
        parser.error("--warmup and --iters must be at least 1")

    peak_reps = 3 if args.quick else 5
    yard = Yardstick(dev) if args.device != "cpu" else None

    def peak_now() -> float:
        if yard is None:
            return sgemm_peak(2048, peak_reps)
        return max(yard.sgemm()[1 if dev.has_events else 0] for _ in range(peak_reps))

    peak_before = peak_now()
    size = sgemm_size(args.device)
    print(f"torch {torch.__version__} on {args.device}, {args.threads} threads, sgemm {peak_before:.1f} GFLOP/s "
          f"({size}^3 fp32, TF32 off), AdamW {adamw}; warm-up {warmup}, fastest of {iters}")
    configs = ([("pair-t", 22, 8)] if args.quick
               else [(r, b, n) for r in ("pair-t", "relative-t") for b, n in SHAPES])
    results = []
    print(f"{'repr':10} {'B':>3} {'n':>2} {'path':10} {'prec':4} {'rows':>5} {'GFLOP':>7} {'ms':>9} {'GFLOP/s':>8}")
    for repr_, b, n in configs:
        for precision in precisions(args.device):
            pair = []
            for factorized in (False, True):
                r = bench_one(repr_, b, n, factorized, warmup, iters, adamw, args.device, precision)
                pair.append(r.pop("losses"))
                results.append(r)
                print(f"{repr_:10} {b:3} {n:2} {'factorised' if factorized else 'naive':10} {precision:4} "
                      f"{r['rows']:5} {r['gflop_per_step']:7.2f} {r['ms']:9.2f} {r['gflops']:8.1f}")
            # Same seed, same batch: before any update both paths compute the same loss (up to
            # float32 rounding). Later losses are not compared: AdamW's first steps move each
            # weight by about lr·sign(g), so rounding-level gradient differences grow. TF32
            # and bf16 round the two paths differently, so only fp32 is checked.
            gap = abs(pair[0][0] - pair[1][0]) / abs(pair[1][0])
            if precision == "fp32" and gap > 1e-5:
                print(f"error: naive and factorised first losses differ by {gap:.2e} relative", file=sys.stderr)
                return 1
    # The peak is measured before and after the steps and the better one kept, so that a
    # moment of contention on a shared machine does not deflate it.
    peak_after = peak_now()
    peak = max(peak_before, peak_after)
    print(f"sgemm peak {peak:.1f} GFLOP/s (before {peak_before:.1f}, after {peak_after:.1f}); efficiency:")
    for r in results:
        r["efficiency"] = r["gflops"] / peak
        print(f"  {r['repr']:10} {r['B']:3} {r['n']:2} {'factorised' if r['factorized'] else 'naive':10} "
              f"{r['precision']:4} {r['efficiency']:6.1%}")
    report = {"torch": torch.__version__, "device": args.device, "threads": args.threads,
              "sgemm_size": size, "sgemm_peak_gflops": peak, "sgemm_samples_gflops": [peak_before, peak_after],
              "adamw": adamw, "warmup": warmup, "iters": iters, "steps": results}
    if yard is not None:
        report["copy_gbps"] = max(yard.copy()[1 if dev.has_events else 0] for _ in range(peak_reps))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
            f.write("\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
