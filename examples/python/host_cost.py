"""What crosses the host per training step at the official shapes, and what copying it costs.

    python examples/python/host_cost.py [--repeat 5]

Counts the bytes of every host copy of one `tgraph.torch.TGraphHead` step (D = 2096,
H1 = 1024, H2 = 512, B = 22, n = 8, pair-t) and times the two large ones on this machine's
adapter: uploading the parameters (after an optimizer step) and reading 6.4 M floats back
(what the parameter gradients cost), each with its numpy/torch conversion.
"""

from __future__ import annotations

import argparse
import time

import torch

from tgraph.torch import TGraphHead

D, H1, H2, B, N_CAM = 2096, 1024, 512, 22, 8


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=5)
    args = p.parse_args(argv)
    head = TGraphHead(D, H1, H2, repr="pair-t")
    n = B * N_CAM
    rows = head.num_rows([s * N_CAM for s in range(B + 1)])
    params = sum(p.numel() for p in head.parameters())
    mb = 1e-6
    sizes = {
        "features [N, D] (to the engine)": 4 * n * D,
        "dL/dfeatures [N, D] (back)": 4 * n * D,
        f"targets + mask, R = {rows} (to the engine)": 4 * rows * 4,
        "parameter gradients (back)": 4 * params,
        "parameters after an optimizer step (to the engine)": 4 * params,
    }
    for k, v in sizes.items():
        print(f"{k:55s} {v * mb:8.2f} MB")
    total = sum(sizes.values())
    engine = total - 2 * 4 * params
    print(f"{'per step, PyTorch optimizer':55s} {total * mb:8.2f} MB")
    label = 'per step, optimizer="engine"'
    print(f"{label:55s} {engine * mb:8.2f} MB")

    up, down = [], []
    for k in range(args.repeat):
        with torch.no_grad():
            for q in head.parameters():
                q.mul_(1.0)  # an in-place change, as an optimizer step makes
        t0 = time.perf_counter()
        head._upload_if_changed()
        up.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        values = head._engine.get_params()
        grads = [torch.from_numpy(values[name]) for name, _ in head.named_parameters()]
        down.append(time.perf_counter() - t0)
        assert sum(g.numel() for g in grads) == params
    print(f"parameter upload {min(up) * 1e3:.1f} ms, 6.4 M-float readback {min(down) * 1e3:.1f} ms "
          f"(best of {args.repeat}, adapter {head.adapter})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
