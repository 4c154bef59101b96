"""Mixed precision: float16 / bfloat16 features (as autocast makes them) run the engine in
float32 from their exact float32 widening; the loss is float32, ``features.grad`` comes back in
the features' dtype, the parameters and their gradients stay float32, and a GradScaler's scale
reaches every gradient."""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys

import pytest
import torch

import tgraph.torch as tt
from conftest import D, H1, H2, RAGGED, REPO, batch

HALF = [torch.float16, torch.bfloat16]


def twin_heads(seed: int, repr_: str = "pair-t"):
    torch.manual_seed(seed)
    a = tt.TGraphHead(D, H1, H2, repr=repr_)
    b = tt.TGraphHead(D, H1, H2, repr=repr_)
    b.load_state_dict(a.state_dict(), strict=True)
    return a, b


@pytest.mark.parametrize("autocast", [False, True])
@pytest.mark.parametrize("dtype", HALF)
def test_half_features_give_exactly_the_results_of_their_float32_cast(dtype, autocast):
    """The engine sees the same float32 values either way, so loss and gradients are equal
    bit for bit; only features.grad is rounded, once, to the features' dtype."""
    features, targets, mask = batch(RAGGED, "pair-t", seed=11)
    half, full = twin_heads(12)

    xh = features.to(dtype).requires_grad_(True)
    ctx = torch.autocast("cpu", dtype=dtype) if autocast else contextlib.nullcontext()
    with ctx:
        loss_h = half(xh, RAGGED, targets, mask)
    loss_h.backward()

    xf = xh.detach().float().requires_grad_(True)
    loss_f = full(xf, RAGGED, targets, mask)
    loss_f.backward()

    assert loss_h.dtype == torch.float32 and loss_h.dim() == 0
    assert torch.equal(loss_h, loss_f)
    assert xh.grad.dtype == dtype
    assert torch.equal(xh.grad, xf.grad.to(dtype))
    for (name, p), (_, q) in zip(half.named_parameters(), full.named_parameters()):
        assert p.dtype == torch.float32 and p.grad.dtype == torch.float32, name
        assert torch.equal(p.grad, q.grad), name
    assert torch.equal(half.predict(xh.detach(), RAGGED), full.predict(xf.detach(), RAGGED))


def test_other_feature_dtypes_are_refused():
    """float64 is refused rather than narrowed silently; integers are no features."""
    torch.manual_seed(0)
    head = tt.TGraphHead(D, H1, H2, repr="pair-t")
    features, targets, mask = batch(RAGGED, "pair-t")
    accepted = r"features must be float32, float16 or bfloat16 \[N, D\] .*got torch\."
    for bad in (features.double(), features.to(torch.int32), features.to(torch.int64)):
        with pytest.raises(TypeError, match=accepted + str(bad.dtype).split(".")[1]):
            head(bad, RAGGED, targets, mask)
        with pytest.raises(TypeError, match=accepted):
            head.predict(bad, RAGGED)
    assert torch.isfinite(head(features, RAGGED, targets, mask))


def test_the_upstream_gradient_multiplies_every_gradient():
    """backward multiplies by grad_output: 3·loss gives exactly 3× the gradients in float32
    (one rounding of the same product either way), and a GradScaler's power of two reaches
    bfloat16 features exactly."""
    features, targets, mask = batch(RAGGED, "pair-t", seed=13)
    one, three = twin_heads(14)
    x1 = features.clone().requires_grad_(True)
    one(x1, RAGGED, targets, mask).backward()
    x3 = features.clone().requires_grad_(True)
    (3.0 * three(x3, RAGGED, targets, mask)).backward()
    assert torch.equal(x3.grad, 3.0 * x1.grad)
    for (name, p), (_, q) in zip(three.named_parameters(), one.named_parameters()):
        assert torch.equal(p.grad, 3.0 * q.grad), name

    plain, scaled = twin_heads(15)
    xb = features.bfloat16().requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = plain(xb, RAGGED, targets, mask)
    loss.backward()
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0**16)
    xs = features.bfloat16().requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss_s = scaled(xs, RAGGED, targets, mask)
    scaler.scale(loss_s).backward()
    assert xs.grad.dtype == torch.bfloat16
    assert torch.equal(xs.grad, 2.0**16 * xb.grad)
    for (name, p), (_, q) in zip(scaled.named_parameters(), plain.named_parameters()):
        assert torch.equal(p.grad, 2.0**16 * q.grad), name


def make_model(seed: int):
    """A small backbone (per-camera inputs [N, 3] -> features [N, D]) and a T-Graph head."""
    torch.manual_seed(seed)
    backbone = torch.nn.Sequential(torch.nn.Linear(3, 32), torch.nn.ReLU(), torch.nn.Linear(32, D))
    head = tt.TGraphHead(D, H1, H2, repr="pair-t")
    return backbone, head


def test_bf16_autocast_with_grad_scaler_trains_like_float32():
    """A backbone + head trained under bf16 autocast with a GradScaler follows the same loop in
    float32. Tolerance: autocast rounds the backbone's inputs, weights and outputs to bfloat16
    (unit roundoff u = 2^-8 = 0.39 %), so each feature is off by a few u; but the loss averages
    these independent errors over all rows, and over these 12 steps every loss must stay within
    u/2 = 0.2 % of the float32 loop's: the bf16 backbone may move the loss less than rounding
    the loss itself to bf16 would (measured: 1.0e-4 relative at most). Plain SGD, not Adam
    (which is nearly scale-invariant), so that a gradient off by the scale (an unscaled or
    doubly scaled backward) shows."""
    _, targets, mask = batch(RAGGED, "pair-t", seed=16)
    inputs = torch.randn(RAGGED[-1], 3, generator=torch.Generator().manual_seed(17))
    steps, lr = 12, 0.05

    backbone, head = make_model(18)
    opt = torch.optim.SGD([*backbone.parameters(), *head.parameters()], lr=lr)
    losses = []
    for _ in range(steps):
        loss = head(backbone(inputs), RAGGED, targets, mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())

    backbone_a, head_a = make_model(18)
    opt_a = torch.optim.SGD([*backbone_a.parameters(), *head_a.parameters()], lr=lr)
    scaler = torch.amp.GradScaler("cpu")
    losses_a = []
    for _ in range(steps):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            features = backbone_a(inputs)
            loss = head_a(features, RAGGED, targets, mask)
        assert features.dtype == torch.bfloat16 and loss.dtype == torch.float32
        features.retain_grad()
        opt_a.zero_grad()
        scaler.scale(loss).backward()
        assert features.grad.dtype == torch.bfloat16
        scaler.step(opt_a)
        scaler.update()
        losses_a.append(loss.item())
    assert scaler.get_scale() == 2.0**16  # no step was skipped (no inf / NaN gradient)
    assert all(p.dtype == torch.float32 for p in [*backbone_a.parameters(), *head_a.parameters()])

    assert losses[-1] < 0.8 * losses[0], losses  # it trains
    for k, (a, b) in enumerate(zip(losses_a, losses)):
        assert abs(a - b) <= 2.0**-9 * abs(b), (k, losses_a, losses)


def test_float16_overflow_under_a_grad_scaler_skips_the_step():
    """A scale that pushes dL/dfeatures past float16's range (65504) gives inf in the float16
    gradient; the scaler sees it in the backbone's gradient, skips the step (nothing changes,
    the head included) and halves its scale."""
    features, targets, mask = batch(RAGGED, "pair-t", seed=19)
    torch.manual_seed(20)
    head = tt.TGraphHead(D, H1, H2, repr="pair-t")
    w = torch.nn.Parameter(torch.ones(D))
    opt = torch.optim.SGD([w, *head.parameters()], lr=0.1)
    before = {k: v.clone() for k, v in head.state_dict().items()}
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0**40)
    x = (features * w).half()
    x.retain_grad()
    scaler.scale(head(x, RAGGED, targets, mask)).backward()
    assert x.grad.dtype == torch.float16 and torch.isinf(x.grad).any()
    scaler.step(opt)
    scaler.update()
    assert torch.equal(w.detach(), torch.ones(D))
    for k, v in head.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert scaler.get_scale() == 2.0**39


def test_docs_amp_example_trains_under_bf16_autocast(tmp_path):
    """docs/python.md's whole AMP loop (the quick start under bf16 autocast with a GradScaler,
    in the section the README's PyTorch snippet links to) runs as written and trains the
    backbone through the head."""
    with open(os.path.join(REPO, "docs", "python.md"), encoding="utf-8") as f:
        doc = f.read()
    section = doc[doc.index("### Mixed precision (AMP)"):]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    runnable = [b for b in blocks if 'GradScaler("cpu")' in b]
    assert len(runnable) == 1, f"one runnable AMP loop in docs/python.md, found {len(runnable)}"
    code = runnable[0]
    assert "torch.autocast" in code and "GradScaler" in code
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, f"failed ({p.returncode}):\n{p.stdout}\n{p.stderr}"
    losses = [float(x) for x in re.findall(r"T-Graph loss ([0-9.]+)", p.stdout)]
    assert len(losses) == 4, p.stdout
    assert losses[-1] < 0.5 * losses[0], p.stdout


def test_engine_optimizer_under_autocast_steps_as_on_the_float32_cast():
    """optimizer="engine": the update inside forward does not see the scale, and bf16 features
    step the head exactly as their float32 cast does; only dL/dfeatures carries the scale."""
    features, targets, mask = batch(RAGGED, "pair-t", seed=21)
    torch.manual_seed(22)
    amp = tt.TGraphHead(D, H1, H2, repr="pair-t", optimizer="engine", lr=1e-2)
    full = tt.TGraphHead(D, H1, H2, repr="pair-t", optimizer="engine", lr=1e-2)
    full.load_state_dict(amp.state_dict(), strict=True)
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0**10)
    for _ in range(3):
        xb = features.bfloat16().requires_grad_(True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            loss_b = amp(xb, RAGGED, targets, mask)
        scaler.scale(loss_b).backward()
        xf = xb.detach().float().requires_grad_(True)
        loss_f = full(xf, RAGGED, targets, mask)
        loss_f.backward()
        assert torch.equal(loss_b, loss_f)
        assert xb.grad.dtype == torch.bfloat16
        assert torch.equal(xb.grad, (2.0**10 * xf.grad).bfloat16())
    for k, v in full.state_dict().items():
        assert torch.equal(amp.state_dict()[k], v), k
