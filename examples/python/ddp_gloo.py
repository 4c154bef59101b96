"""DistributedDataParallel over tgraph.torch.TGraphHead with the gloo backend.

Two processes on this machine, each with half of a batch, train the head with
torch.optim.SGD; every rank ends with the same parameters, equal (within float32 rounding)
to one process trained on the whole batch. Each rank runs its own tgraph engine.

    python examples/python/ddp_gloo.py [--steps 3] [--out DIR]

Prints the largest difference between the ranks and to the single-process run; exits 1 when
they disagree.
"""

from __future__ import annotations

import argparse
import math
import os
import socket
import sys
import tempfile

import numpy as np
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch.nn.parallel import DistributedDataParallel as DDP

import tgraph
from tgraph.torch import TGraphHead

D, H1, H2 = 12, 32, 16
OFFSETS = [0, 3, 7, 9, 14]  # 4 sequences, n = 3, 4, 2, 5
WORLD = 2


def full_batch():
    """(features [N, D], targets, mask) of a fixed ragged batch of cameras on rings."""
    g = torch.Generator().manual_seed(11)
    n = OFFSETS[-1]
    a = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
    y = torch.rand(n, generator=g, dtype=torch.float64) - 0.5
    c, s, z = a.cos(), a.sin(), torch.zeros(n, dtype=torch.float64)
    r = torch.stack([torch.stack([-s, z, c], 1), torch.stack([z, z + 1, z], 1), torch.stack([-c, z, -s], 1)], 1)
    t = torch.stack([z, -y, z + 3.0], 1)
    targets, mask = tgraph.build_targets(r, t, OFFSETS, repr="pair-t")
    features = torch.randn(n, D, generator=g)
    return features, torch.from_numpy(targets), torch.from_numpy(mask)


def shard(rank: int, world: int):
    """The sequences of one rank: a contiguous share of the batch, offsets rebased to 0."""
    features, targets, mask = full_batch()
    b = len(OFFSETS) - 1
    s0, s1 = rank * b // world, (rank + 1) * b // world
    k = 2  # pair-t: two rows per pair
    row_off = [0]
    for s in range(b):
        n = OFFSETS[s + 1] - OFFSETS[s]
        row_off.append(row_off[-1] + k * n * (n - 1) // 2)
    cams = slice(OFFSETS[s0], OFFSETS[s1])
    rws = slice(row_off[s0], row_off[s1])
    offs = [o - OFFSETS[s0] for o in OFFSETS[s0:s1 + 1]]
    return features[cams], offs, targets[rws], mask[rws]


def train(head: torch.nn.Module, module: torch.nn.Module, data, steps: int) -> None:
    # SGD keeps the comparison honest: its update is linear in the gradient, so float32
    # rounding in the all-reduce stays float32 rounding in the parameters.
    opt = torch.optim.SGD(module.parameters(), lr=0.1, momentum=0.9)
    features, offs, targets, mask = data
    for _ in range(steps):
        opt.zero_grad()
        module(features, offs, targets, mask).backward()
        opt.step()


def worker(rank: int, world: int, init: str, steps: int, out: str) -> None:
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    torch.manual_seed(0)  # the same initial parameters on every rank (DDP broadcasts anyway)
    head = TGraphHead(D, H1, H2, repr="pair-t")
    train(head, DDP(head), shard(rank, world), steps)
    torch.save(head.state_dict(), os.path.join(out, f"rank{rank}.pt"))
    dist.destroy_process_group()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--out", default=None, help="where the ranks save their state_dicts")
    args = p.parse_args(argv)
    out = args.out or tempfile.mkdtemp(prefix="tgraph-ddp-")
    mp.spawn(worker, args=(WORLD, f"tcp://127.0.0.1:{free_port()}", args.steps, out), nprocs=WORLD)

    torch.manual_seed(0)
    start = TGraphHead(D, H1, H2, repr="pair-t").state_dict()
    torch.manual_seed(0)
    single = TGraphHead(D, H1, H2, repr="pair-t")
    features, targets, mask = full_batch()
    train(single, single, (features, OFFSETS, targets, mask), args.steps)
    ranks = [torch.load(os.path.join(out, f"rank{r}.pt")) for r in range(WORLD)]
    between = max(float((ranks[0][k] - ranks[r][k]).abs().max()) for r in range(1, WORLD) for k in ranks[0])
    to_single = max(float((ranks[0][k] - v).abs().max()) for k, v in single.state_dict().items())
    moved = min(float((ranks[0][k] - v).abs().max()) for k, v in start.items())
    print(f"max |rank0 - rank1| = {between:.3e}, max |rank0 - single process| = {to_single:.3e}, "
          f"smallest per-tensor move {moved:.3e}")
    ok = between == 0.0 and to_single < 1e-5 and moved > 1e-4
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
