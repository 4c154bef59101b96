"""The GIL is released while the engine works: another Python thread runs during a step."""

from __future__ import annotations

import threading
import time

import torch

import tgraph.torch as tt
from conftest import batch


def test_other_threads_run_during_an_engine_call():
    torch.manual_seed(0)
    offsets = [8 * s for s in range(17)]  # B = 16, n = 8: a call long enough to observe
    head = tt.TGraphHead(32, 256, 128, repr="pair-t")
    features, targets, mask = batch(offsets, "pair-t", dim=32)
    head(features, offsets, targets, mask)  # warm up: pipelines, layout, upload
    f = features.numpy()
    stamps, stop = [], threading.Event()

    def tick():
        while not stop.is_set():
            stamps.append(time.perf_counter())
            time.sleep(0.0005)

    th = threading.Thread(target=tick)
    th.start()
    try:
        time.sleep(0.01)
        t0 = time.perf_counter()
        head._engine.gradients(f, offsets, targets, mask)
        t1 = time.perf_counter()
    finally:
        stop.set()
        th.join()
    inside = [s for s in stamps if t0 + 0.1 * (t1 - t0) < s < t1 - 0.1 * (t1 - t0)]
    # Holding the GIL for the whole call would leave the ticker no chance to run inside it.
    print(f"{len(inside)} ticks inside a {t1 - t0:.3f} s call")
    assert len(inside) >= 5, (len(inside), t1 - t0)
