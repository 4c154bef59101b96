"""The head behaves like a torch module: copies and pickles, the engine optimizer's state in
the state_dict (a resumed run continues bit for bit), set_engine_lr changing only the rate,
bool masks, padded batches, the documented error for a non-finite step, the CPU-fallback
warning, and type stubs for the native module."""

from __future__ import annotations

import ast
import copy
import os
import pickle
import warnings

import numpy as np
import pytest
import torch

import tgraph
import tgraph.torch as tt
from conftest import D, H1, H2, RAGGED, batch, ref


def engine_head(**kw):
    torch.manual_seed(0)
    return tt.TGraphHead(D, H1, H2, optimizer="engine", **kw)


def train(head, steps, seed=0):
    losses = []
    for k in range(steps):
        features, targets, mask = batch(RAGGED, head.repr, seed=seed + k)
        losses.append(float(head(features, RAGGED, targets, mask).detach()))
    return losses


def params_of(head):
    return {k: v.clone() for k, v in head.state_dict().items() if not k.startswith(tt.ENGINE_OPTIMIZER_PREFIX)}


def assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_engine_optimizer_state_resumes_bit_for_bit():
    a = engine_head(lr=1e-2)
    train(a, 3)
    state = a.state_dict()
    assert state[tt.ENGINE_OPTIMIZER_PREFIX + "step"].item() == 3
    assert any(k.startswith(tt.ENGINE_OPTIMIZER_PREFIX + "exp_avg_sq.") for k in state)
    b = engine_head(lr=1e-2)
    b.load_state_dict(state, strict=True)
    assert train(a, 3, seed=10) == train(b, 3, seed=10)
    assert_same(params_of(a), params_of(b))
    # The official module loads the twelve official tensors of it.
    official = ref.TGraphHead(D, H1, H2)
    official.load_state_dict(a.official_state(), strict=True)
    assert list(tt.official_state_dict(state, prefix="")) == list(ref.PARAM_NAMES)
    # Without the optimizer's state the moments restart, and the runs part.
    c = engine_head(lr=1e-2)
    c.load_state_dict(params_of(a), strict=True)
    train(a, 1, seed=20)
    train(c, 1, seed=20)
    assert any(not torch.equal(params_of(a)[k], params_of(c)[k]) for k in params_of(a))


def test_default_state_dict_stays_official():
    head = tt.TGraphHead(D, H1, H2)
    assert list(head.state_dict()) == list(ref.PARAM_NAMES)
    with pytest.raises(RuntimeError, match="engine optimizer state"):
        head.load_state_dict(engine_head().state_dict(), strict=True)


def test_set_engine_lr_changes_only_the_rate():
    settings = dict(betas=(0.8, 0.95), eps=1e-6, weight_decay=0.2)
    a = engine_head(lr=1e-3, **settings)
    a.set_engine_lr(5e-3)
    assert a.engine_adamw == {"lr": 5e-3, **settings}
    b = engine_head(lr=5e-3, **settings)
    train(a, 2)
    train(b, 2)
    assert_same(params_of(a), params_of(b))
    a.set_engine_adamw(weight_decay=0.0)
    assert a.engine_adamw == {"lr": 5e-3, "betas": (0.8, 0.95), "eps": 1e-6, "weight_decay": 0.0}


@pytest.mark.parametrize("optimizer", [None, "engine"])
def test_deepcopy_and_pickle_rebuild_the_engine(optimizer):
    torch.manual_seed(0)
    head = tt.TGraphHead(D, H1, H2, optimizer=optimizer, lr=1e-2)
    train(head, 2)
    for twin in (copy.deepcopy(head), pickle.loads(pickle.dumps(head))):
        assert twin._engine is not head._engine
        assert_same(params_of(twin), params_of(head))
        if optimizer == "engine":
            # The copy carries the optimizer's moments: both continue alike.
            ref_copy = copy.deepcopy(head)
            assert train(twin, 2, seed=5) == train(ref_copy, 2, seed=5)
            assert_same(params_of(twin), params_of(ref_copy))
        else:
            features, targets, mask = batch(RAGGED, head.repr, seed=9)
            assert float(twin(features, RAGGED, targets, mask)) == float(head(features, RAGGED, targets, mask))


def test_an_averaged_model_of_the_head():
    torch.manual_seed(0)
    head = tt.TGraphHead(D, H1, H2)
    ema = torch.optim.swa_utils.AveragedModel(head)
    ema.update_parameters(head)
    features, targets, mask = batch(RAGGED, head.repr)
    assert float(ema(features, RAGGED, targets, mask)) == float(head(features, RAGGED, targets, mask))


def test_bool_and_integer_masks_equal_float_ones():
    torch.manual_seed(0)
    head = tt.TGraphHead(D, H1, H2)
    features, targets, mask = batch(RAGGED, head.repr)
    want = float(head(features, RAGGED, targets, mask))
    on = torch.as_tensor(mask) > 0.5
    for m in (on, on.to(torch.int64), on.numpy(), on.numpy().astype(np.uint8)):
        assert float(head(features, RAGGED, targets, m)) == want
    with pytest.raises(TypeError, match="mask"):
        head(features, RAGGED, targets, np.array(["x"] * len(mask)))


def test_pack_builds_the_packed_layout_and_passes_gradients_back():
    counts = [2, 3, 4]
    padded = torch.zeros(3, 4, D)
    valid = torch.zeros(3, 4, dtype=torch.bool)
    features, targets, mask = batch(RAGGED, "pair-t")
    for s, n in enumerate(counts):
        padded[s, :n] = features[RAGGED[s]:RAGGED[s + 1]]
        valid[s, :n] = True
    padded.requires_grad_(True)
    packed, offsets = tt.pack(padded, valid)
    assert offsets.tolist() == RAGGED
    assert torch.equal(packed, features)
    torch.manual_seed(0)
    head = tt.TGraphHead(D, H1, H2)
    head(packed, offsets, targets, mask).backward()
    assert padded.grad is not None and padded.grad[~valid].abs().sum() == 0
    assert padded.grad[valid].abs().sum() > 0
    with pytest.raises(ValueError, match="valid views must come first"):
        tt.pack(padded.detach(), valid.flip(1))
    with pytest.raises(ValueError, match=r"\[B, n_max, D\]"):
        tt.pack(features, valid)


def test_a_step_with_non_finite_values_raises_and_changes_nothing():
    head = engine_head()
    train(head, 1)
    # Finite weights large enough that the first layer overflows to inf, and the rest to NaN.
    state = head.state_dict()
    state["embed_feature.weight"] = torch.full_like(state["embed_feature.weight"], 3e38)
    head.load_state_dict(state)
    before = params_of(head)
    features, targets, mask = batch(RAGGED, head.repr)
    with pytest.raises(tgraph.TGraphDeviceError, match="non-finite values first produced by"):
        head(features, RAGGED, targets, mask)
    assert_same(params_of(head), before)
    assert head._engine.optimizer_steps() == 1
    # And the head goes on once its weights are sane again.
    state["embed_feature.weight"] = torch.zeros_like(state["embed_feature.weight"])
    head.load_state_dict(state)
    train(head, 1)
    assert head._engine.optimizer_steps() == 2


def test_cpu_fallback_warns_once_when_cuda_is_there(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(tt, "_CPU_FALLBACK_WARNED", False)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        head = tt.TGraphHead(D, H1, H2)
        tt.TGraphHead(D, H1, H2)
    assert head._engine.device_type == "Cpu"
    fallback = [w for w in seen if "CPU adapter" in str(w.message)]
    assert len(fallback) == 1 and "Vulkan" in str(fallback[0].message)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(tt, "_CPU_FALLBACK_WARNED", False)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        tt.TGraphHead(D, H1, H2)
    assert not [w for w in seen if "CPU adapter" in str(w.message)]


def test_adapters_report_the_pci_bus_id():
    for a in tgraph.adapters():
        assert "pci_bus_id" in a and isinstance(a["pci_bus_id"], str)


def test_the_type_stubs_cover_the_native_module():
    stub = os.path.join(os.path.dirname(tgraph.__file__), "_tgraph.pyi")
    tree = ast.parse(open(stub).read())
    top = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    native = {n for n in dir(tgraph._tgraph) if not n.startswith("_")}
    assert native <= top, f"no stub for {sorted(native - top)}"
    head = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Head")
    stubbed = {n.name for n in head.body if isinstance(n, ast.FunctionDef)}
    methods = {n for n in dir(tgraph._tgraph.Head) if not n.startswith("_")}
    assert methods <= stubbed, f"Head: no stub for {sorted(methods - stubbed)}"


class _Props:
    name, pci_domain_id, pci_bus_id, pci_device_id = "Fake GPU", 0, 0x41, 0


def test_adapter_for_cuda_matches_the_pci_bus_id(monkeypatch):
    listed = [{"name": "llvmpipe", "backend": "Vulkan", "pci_bus_id": ""},
              {"name": "NVIDIA H100", "backend": "Vulkan", "pci_bus_id": "0000:41:00.0"}]
    monkeypatch.setattr(tt, "tgraph_adapters", lambda: listed)
    monkeypatch.setattr(torch.cuda, "get_device_properties", lambda i: _Props())
    assert tt.adapter_for_cuda(0) == 1
    assert tt.adapter_for_cuda("cuda:0") == 1
    listed[1]["pci_bus_id"] = "00000000:41:00.0"  # nvidia-smi's form
    assert tt.adapter_for_cuda(torch.device("cuda", 0)) == 1
    listed[1]["pci_bus_id"] = "0000:42:00.0"
    with pytest.raises(tgraph.TGraphError, match=r"cuda:0 \(Fake GPU, PCI 0000:41:00\).*#1 NVIDIA H100"):
        tt.adapter_for_cuda(0)
    with pytest.raises(ValueError, match="not a CUDA device"):
        tt.adapter_for_cuda("cpu")
    with pytest.raises(ValueError, match="adapter or device"):
        tt.TGraphHead(D, H1, H2, adapter=0, device=0)
