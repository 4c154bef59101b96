"""Bad input raises a Python exception carrying the engine's message; nothing crashes, and
the head still works afterwards."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import tgraph
import tgraph.torch as tt
from conftest import D, H1, H2, RAGGED, batch, ring_poses


@pytest.fixture(scope="module")
def head():
    torch.manual_seed(0)
    return tt.TGraphHead(D, H1, H2, repr="pair-t")


def test_wrong_feature_dtype(head):
    features, targets, mask = batch(RAGGED, "pair-t")
    with pytest.raises(TypeError, match="features must be float32"):
        head(features.double(), RAGGED, targets, mask)
    with pytest.raises(TypeError, match="offsets must be an integer array"):
        head(features, torch.tensor(RAGGED, dtype=torch.float32), targets, mask)
    with pytest.raises(TypeError, match="R must be float64 or float32"):
        tgraph.build_targets(np.zeros((9, 3, 3), dtype=np.int64), np.zeros((9, 3)), RAGGED)


def test_wrong_shapes(head):
    features, targets, mask = batch(RAGGED, "pair-t")
    with pytest.raises(tgraph.TGraphError, match=r"shape mismatch for features: expected \[N, 6\], got \[9, 5\]"):
        head(features[:, :5].contiguous(), RAGGED, targets, mask)
    with pytest.raises(tgraph.TGraphError, match=r"shape mismatch for features: expected \[9, 6\], got \[8, 6\]"):
        head(features[:8], RAGGED, targets, mask)
    with pytest.raises(tgraph.TGraphError, match=r"shape mismatch for targets \(20 rows for pair-t\)"):
        head(features, RAGGED, targets[:-1], mask)
    with pytest.raises(tgraph.TGraphError, match=r"shape mismatch for mask"):
        head(features, RAGGED, targets, mask[:-1])
    r, t = ring_poses(RAGGED)
    with pytest.raises(tgraph.TGraphError, match=r"shape mismatch for t: expected \[9, 3\]"):
        tgraph.build_targets(r, t[:8], RAGGED)


def test_non_finite_values(head):
    features, targets, mask = batch(RAGGED, "pair-t")
    bad = features.clone()
    bad[4, 2] = float("nan")
    with pytest.raises(tgraph.TGraphError, match=r"features: non-finite value NaN at index 26"):
        head(bad, RAGGED, targets, mask)
    bad_t = targets.copy()
    bad_t[3, 1] = np.inf
    with pytest.raises(tgraph.TGraphError, match=r"targets: non-finite value inf at index 10"):
        head(features, RAGGED, bad_t, mask)
    r, t = ring_poses(RAGGED)
    t[2, 0] = np.nan
    with pytest.raises(tgraph.TGraphError, match="non-finite"):
        tgraph.build_targets(r, t, RAGGED)


def test_sequences_need_two_cameras(head):
    features, targets, mask = batch(RAGGED, "pair-t")
    with pytest.raises(tgraph.TGraphError, match=r"sequence 1 has n = 1 cameras; T-Graph needs n ≥ 2"):
        head(features[:3], [0, 2, 3], targets, mask)
    r, t = ring_poses([0, 3])
    with pytest.raises(tgraph.TGraphError, match="needs n ≥ 2"):
        tgraph.build_targets(r, t, [0, 2, 3])
    with pytest.raises(tgraph.TGraphError, match=r"shape mismatch for features: expected \[5, 6\], got \[9, 6\]"):
        head(features, [0, 2, 5], targets, mask)
    with pytest.raises(tgraph.TGraphError, match="offsets end at 5 but there are 9 camera rows"):
        tgraph.build_targets(*ring_poses(RAGGED), [0, 2, 5])


def test_bad_settings():
    with pytest.raises(ValueError, match="unknown representation"):
        tt.TGraphHead(D, repr="pair_t")
    with pytest.raises(tgraph.TGraphError, match="head sizes must be positive"):
        tt.TGraphHead(0, H1, H2)
    with pytest.raises(tgraph.TGraphError, match="no adapter matches"):
        tt.TGraphHead(D, H1, H2, adapter="no-such-adapter")
    with pytest.raises(tgraph.TGraphError, match="invalid input: unknown representation"):
        tgraph.build_targets(*ring_poses([0, 3]), [0, 3], repr="pair")


def test_input_and_device_errors_are_distinct_classes():
    # Bad input is a ValueError; a GPU failure (a lost device, out of memory) a RuntimeError.
    assert issubclass(tgraph.TGraphError, ValueError)
    assert issubclass(tgraph.TGraphDeviceError, RuntimeError)
    assert not issubclass(tgraph.TGraphDeviceError, ValueError)
    assert not issubclass(tgraph.TGraphError, RuntimeError)


def test_head_still_works_after_errors(head):
    features, targets, mask = batch(RAGGED, "pair-t")
    loss = head(features, RAGGED, targets, mask)
    assert torch.isfinite(loss)
