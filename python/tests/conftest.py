"""Shared helpers of the Python tests: the PyTorch reference head, small random batches and
the repository's CLI binary."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from typing import List, Tuple

import numpy as np
import pytest
import torch

# The quick kernel tier: the long blocks would compile in the background of every process.
os.environ.setdefault("TGRAPH_KERNEL_TIER", "quick")

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
sys.path.insert(0, os.path.join(REPO, "scripts"))

import tgraph_reference as ref  # noqa: E402

# Small sizes keep the suite fast on two CPU cores; every layer is still exercised.
D, H1, H2 = 6, 16, 8
RAGGED = [0, 2, 5, 9]  # n = 2, 3, 4


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> Tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) of a camera at ``eye`` looking at ``target`` (OpenCV axes)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(np.asarray(up), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])  # rows: camera axes in world coordinates
    return r, -r @ eye


def ring_poses(offsets: List[int], seed: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """Cameras on jittered rings around the origin, every sequence looking at the centre."""
    rng = np.random.default_rng(seed)
    rs, ts = [], []
    for s in range(len(offsets) - 1):
        n = offsets[s + 1] - offsets[s]
        for k in range(n):
            a = 2 * math.pi * k / n + rng.uniform(-0.3, 0.3)
            eye = np.array([3 * math.cos(a), rng.uniform(-0.5, 0.5), 3 * math.sin(a)])
            r, t = look_at(eye, rng.normal(0, 0.1, 3))
            rs.append(r)
            ts.append(t)
    return np.stack(rs), np.stack(ts)


def batch(offsets: List[int], repr_: str, seed: int = 0, dim: int = D):
    """(features [N, D] float32, targets [R, 3], mask [R]) of a random batch."""
    import tgraph

    g = torch.Generator().manual_seed(seed)
    features = torch.randn(offsets[-1], dim, generator=g)
    r, t = ring_poses(offsets, seed)
    targets, mask = tgraph.build_targets(r, t, offsets, repr=repr_)
    return features, targets, mask


def reference_loss(head_ref: "ref.TGraphHead", features: torch.Tensor, offsets, targets, mask,
                   repr_: str, reduction: str) -> torch.Tensor:
    pred = ref.predict(head_ref, features, offsets, repr_)
    dt = features.dtype
    return ref.tgraph_loss(pred, torch.as_tensor(targets, dtype=dt), torch.as_tensor(mask, dtype=dt),
                           offsets, repr_, reduction)


def reference_like(head) -> "ref.TGraphHead":
    """The PyTorch reference module with the parameters of a tgraph head."""
    r = ref.TGraphHead(head.feature_dim, head.hidden1, head.hidden2, head.negative_slope)
    r.load_state_dict(head.official_state(), strict=True)
    return r


@pytest.fixture(scope="session")
def tgraph_cli() -> str:
    """The repository's `tgraph` binary (TGRAPH_BIN, else built with cargo in debug)."""
    path = os.environ.get("TGRAPH_BIN")
    if path:
        return path
    subprocess.run(["cargo", "build", "-q", "--bin", "tgraph"], cwd=REPO, check=True)
    path = os.path.join(os.environ.get("CARGO_TARGET_DIR", os.path.join(REPO, "target")), "debug", "tgraph")
    assert os.path.exists(path), f"cargo build did not produce {path}"
    return path


def pytest_sessionfinish(session, exitstatus):
    """In CI a skipped test is a failed run: everything the tests need is installed there."""
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = len(reporter.stats.get("skipped", [])) if reporter else 0
    if os.environ.get("CI") and skipped and session.exitstatus == 0:
        session.exitstatus = 1
