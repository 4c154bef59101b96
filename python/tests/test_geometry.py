"""The geometry functions give what the `tgraph` CLI gives on the same input."""

from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest
import torch

import tgraph
from conftest import REPO, ref, ring_poses

RIG = os.path.join(REPO, "tests", "data", "tum_fr1_xyz_groundtruth.txt")


@pytest.mark.parametrize("repr_", ["pair-t", "relative-t"])
def test_build_targets_and_load_rig_match_the_cli(tmp_path, tgraph_cli, repr_):
    out = tmp_path / "targets.safetensors"
    subprocess.run([tgraph_cli, "targets", RIG, "--repr", repr_, "--n", "5", "--n-min", "2",
                    "--sequences", "6", "--seed", "3", "--out", str(out)], check=True,
                   capture_output=True)
    cli, meta = ref.read_safetensors(str(out))
    assert meta["repr"] == repr_
    r, t, offsets = cli["R"].numpy(), cli["t"].numpy(), cli["offsets"].numpy()
    targets, mask = tgraph.build_targets(r, t, offsets, repr=repr_,
                                         theta_min_deg=float(meta["theta_min_deg"]))
    assert targets.dtype == np.float32 and mask.dtype == np.float32
    np.testing.assert_array_equal(targets, cli["targets"].numpy())
    np.testing.assert_array_equal(mask, cli["mask"].numpy())
    # Torch tensors and float32 poses are accepted too.
    t32, m32 = tgraph.build_targets(cli["R"].float(), cli["t"].float(), cli["offsets"], repr=repr_)
    np.testing.assert_allclose(t32, targets, atol=1e-5)

    rig = tgraph.load_rig(RIG)
    assert rig["kind"] == "trajectory" and rig["format"] == "tum"
    frames = cli["frames"].numpy()
    np.testing.assert_array_equal(rig["R"][frames], r)
    np.testing.assert_array_equal(rig["t"][frames], t)
    assert len(rig["names"]) == rig["R"].shape[0]


def test_metrics_match_the_cli(tmp_path, tgraph_cli):
    offsets = [0, 3, 7, 10, 14]
    gt_r, gt_t = ring_poses(offsets, seed=5)
    rng = np.random.default_rng(6)
    pred_r, pred_t = [], []
    for r, t in zip(gt_r, gt_t):
        a = rng.normal(0, 0.15, 3)
        k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        rot = np.eye(3) + np.sin(np.linalg.norm(a)) / np.linalg.norm(a) * k + \
            (1 - np.cos(np.linalg.norm(a))) / np.linalg.norm(a) ** 2 * k @ k
        pred_r.append(rot @ r)
        pred_t.append(t + rng.normal(0, 0.4, 3))
    pred_r, pred_t = np.stack(pred_r), np.stack(pred_t)
    for name, (r, t) in {"pred": (pred_r, pred_t), "gt": (gt_r, gt_t)}.items():
        ref.write_safetensors(str(tmp_path / f"{name}.safetensors"),
                              {"R": torch.from_numpy(r), "t": torch.from_numpy(t),
                               "offsets": torch.tensor(offsets, dtype=torch.int64)}, {})
    text = subprocess.run([tgraph_cli, "metrics", "--pred", str(tmp_path / "pred.safetensors"),
                           "--gt", str(tmp_path / "gt.safetensors"), "--json"], check=True,
                          capture_output=True, text=True).stdout
    cli = json.loads(text)
    ours = tgraph.metrics(pred_r, pred_t, gt_r, gt_t, np.array(offsets, dtype=np.int64))
    assert ours == cli
    assert set(ours) == {"3", "4"}
    assert set(ours["4"]) == {"rotation_acc", "camera_center_acc", "translation_acc", "sequences"}
    # Not every accuracy is 1 or 0: the comparison covers real values.
    assert any(0 < v["translation_acc"] < 1 or 0 < v["rotation_acc"] < 1 for v in ours.values())


def test_adapters_match_the_cli(tgraph_cli):
    text = subprocess.run([tgraph_cli, "adapters", "--json"], check=True, capture_output=True,
                          text=True).stdout
    ours = tgraph.adapters()
    assert ours == json.loads(text)
    assert ours and {"name", "backend", "device_type", "max_storage_binding"} <= set(ours[0])
