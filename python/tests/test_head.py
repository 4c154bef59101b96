"""tgraph.torch.TGraphHead against the official module structure in PyTorch: loss,
dL/dfeatures and every parameter gradient, both representations, both reductions, ragged n,
with the reference in float64 and in float32."""

from __future__ import annotations

import pytest
import torch

import tgraph.torch as tt
from conftest import D, H1, H2, RAGGED, batch, reference_like, reference_loss, ref


def max_rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest difference relative to the reference's largest magnitude."""
    return float((a.double() - b.double()).abs().max() / b.double().abs().max().clamp_min(1e-30))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("repr_", ["pair-t", "relative-t"])
@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_loss_and_gradients_match_reference(dtype, repr_, reduction):
    torch.manual_seed(1)
    head = tt.TGraphHead(D, H1, H2, repr=repr_, reduction=reduction)
    features, targets, mask = batch(RAGGED, repr_, seed=2)
    assert mask.min() >= 0 and targets.shape == (head.num_rows(RAGGED), 3)

    x = features.clone().requires_grad_(True)
    loss = head(x, RAGGED, targets, mask)
    assert loss.dim() == 0 and loss.dtype == torch.float32
    loss.backward()

    r = reference_like(head).to(dtype)
    xr = features.to(dtype).requires_grad_(True)
    lr = reference_loss(r, xr, RAGGED, targets, mask, repr_, reduction)
    lr.backward()

    assert abs(float(loss) - float(lr)) <= 1e-5 * abs(float(lr))
    assert max_rel(x.grad, xr.grad) < 1e-4
    ours = dict(head.named_parameters())
    for name, p in r.named_parameters():
        assert ours[name].grad is not None, name
        assert ours[name].grad.dtype == torch.float32
        assert max_rel(ours[name].grad, p.grad) < 1e-4, name


def test_features_without_grad_give_parameter_gradients_only():
    torch.manual_seed(0)
    head = tt.TGraphHead(D, H1, H2, repr="pair-t")
    features, targets, mask = batch(RAGGED, "pair-t")
    loss = head(features, RAGGED, targets, mask)
    loss.backward()
    assert features.grad is None
    assert all(p.grad is not None for p in head.parameters())


def test_training_with_a_torch_optimizer_follows_the_reference():
    """Five AdamW steps by torch.optim on our parameters equal the same on the reference."""
    torch.manual_seed(3)
    head = tt.TGraphHead(D, H1, H2, repr="relative-t")
    r = reference_like(head)
    opt = torch.optim.AdamW(head.parameters(), lr=1e-2)
    opt_r = torch.optim.AdamW(r.parameters(), lr=1e-2)
    features, targets, mask = batch(RAGGED, "relative-t", seed=4)
    for _ in range(5):
        opt.zero_grad()
        head(features, RAGGED, targets, mask).backward()
        opt.step()
        opt_r.zero_grad()
        reference_loss(r, features, RAGGED, targets, mask, "relative-t", "mean").backward()
        opt_r.step()
    for name, p in r.named_parameters():
        assert max_rel(dict(head.named_parameters())[name].detach(), p.detach()) < 1e-4, name


def test_grad_scaler_scale_arrives_as_the_upstream_gradient():
    torch.manual_seed(5)
    features, targets, mask = batch(RAGGED, "pair-t", seed=6)
    plain = tt.TGraphHead(D, H1, H2, repr="pair-t")
    scaled = tt.TGraphHead(D, H1, H2, repr="pair-t")
    scaled.load_state_dict(plain.state_dict(), strict=True)

    x = features.clone().requires_grad_(True)
    plain(x, RAGGED, targets, mask).backward()
    opt = torch.optim.SGD(plain.parameters(), lr=0.1)
    opt.step()

    scaler = torch.amp.GradScaler("cpu", init_scale=1024.0)
    xs = features.clone().requires_grad_(True)
    opt_s = torch.optim.SGD(scaled.parameters(), lr=0.1)
    loss = scaled(xs, RAGGED, targets, mask)
    scaler.scale(loss).backward()
    # The scale multiplies every gradient the engine hands back (exactly: a power of two).
    assert torch.equal(xs.grad, 1024.0 * x.grad)
    for (name, p), (_, q) in zip(scaled.named_parameters(), plain.named_parameters()):
        assert torch.equal(p.grad, 1024.0 * q.grad), name
    scaler.step(opt_s)
    scaler.update()
    for (name, p), (_, q) in zip(scaled.named_parameters(), plain.named_parameters()):
        assert torch.allclose(p, q, rtol=0, atol=1e-7), name


def test_parameters_are_uploaded_only_when_they_changed():
    torch.manual_seed(0)
    head = tt.TGraphHead(D, H1, H2, repr="pair-t")
    uploads = []
    real = head._engine

    class Counting:
        def __getattr__(self, name):
            return getattr(real, name)

        def set_params(self, values):
            uploads.append(1)
            return real.set_params(values)

    head._engine = Counting()
    features, targets, mask = batch(RAGGED, "pair-t")
    opt = torch.optim.SGD(head.parameters(), lr=0.1)
    head(features, RAGGED, targets, mask).backward()
    assert len(uploads) == 1  # the first forward
    head(features, RAGGED, targets, mask)
    head(features, RAGGED, targets, mask)
    assert len(uploads) == 1  # nothing changed
    opt.step()
    l2 = head(features, RAGGED, targets, mask)
    assert len(uploads) == 2  # the optimizer step changed them
    r = reference_like(head)
    assert abs(float(l2) - float(reference_loss(r, features, RAGGED, targets, mask, "pair-t", "mean"))) < 1e-5


def test_engine_optimizer_matches_torch_adamw():
    """optimizer="engine": the fused AdamW on the GPU equals torch.optim.AdamW."""
    torch.manual_seed(7)
    head = tt.TGraphHead(D, H1, H2, repr="pair-t", optimizer="engine", lr=1e-2, weight_decay=0.05)
    r = reference_like(head)
    opt_r = torch.optim.AdamW(r.parameters(), lr=1e-2, weight_decay=0.05)
    features, targets, mask = batch(RAGGED, "pair-t", seed=8)
    losses, losses_r = [], []
    for _ in range(4):
        x = features.clone().requires_grad_(True)
        loss = head(x, RAGGED, targets, mask)
        loss.backward()
        losses.append(float(loss))
        xr = features.clone().requires_grad_(True)
        opt_r.zero_grad()
        lr = reference_loss(r, xr, RAGGED, targets, mask, "pair-t", "mean")
        lr.backward()
        opt_r.step()
        losses_r.append(float(lr))
        assert max_rel(x.grad, xr.grad) < 1e-4
    assert all(p.grad is None for p in head.parameters())
    for a, b in zip(losses, losses_r):
        assert abs(a - b) <= 1e-5 * abs(b)
    state = head.state_dict()  # brings the engine's parameters back
    for name, p in r.named_parameters():
        assert max_rel(state[name], p.detach()) < 1e-4, name
    # Evaluation does not step.
    head.eval()
    with torch.no_grad():
        e1 = float(head(features, RAGGED, targets, mask))
        e2 = float(head(features, RAGGED, targets, mask))
    assert e1 == e2


def test_predict_matches_reference():
    torch.manual_seed(9)
    head = tt.TGraphHead(D, H1, H2, repr="pair-t")
    features, _, _ = batch(RAGGED, "pair-t")
    y = head.predict(features, RAGGED)
    yr = ref.predict(reference_like(head), features, RAGGED, "pair-t")
    assert max_rel(y, yr.detach()) < 1e-5
