"""The head's state_dict is an official one: exactly the official names, strict loading both
ways, and the prefix of the official training checkpoints."""

from __future__ import annotations

import pytest
import torch

import tgraph.torch as tt
from conftest import D, H1, H2, RAGGED, batch, ref, reference_loss


def test_state_dict_holds_exactly_the_official_names():
    head = tt.TGraphHead(D, H1, H2)
    assert list(head.state_dict()) == list(ref.PARAM_NAMES)
    assert [n for n, _ in head.named_parameters()] == list(ref.PARAM_NAMES)
    assert all(isinstance(p, torch.nn.Parameter) and p.requires_grad for p in head.parameters())


def test_load_state_dict_strict_both_ways():
    torch.manual_seed(0)
    official = ref.TGraphHead(D, H1, H2)
    head = tt.TGraphHead(D, H1, H2, repr="relative-t")
    head.load_state_dict(official.state_dict(), strict=True)
    features, targets, mask = batch(RAGGED, "relative-t")
    # The engine uses the loaded values (they were uploaded because they changed).
    loss = head(features, RAGGED, targets, mask)
    expect = reference_loss(official, features, RAGGED, targets, mask, "relative-t", "mean")
    assert abs(float(loss) - float(expect)) <= 1e-5 * abs(float(expect))

    back = ref.TGraphHead(D, H1, H2)
    back.load_state_dict(head.state_dict(), strict=True)
    for name, p in back.named_parameters():
        assert torch.equal(p, official.state_dict()[name]), name

    with pytest.raises(RuntimeError, match="Unexpected key"):
        head.load_state_dict({**official.state_dict(), "extra.weight": torch.zeros(1)}, strict=True)


def test_official_checkpoint_under_its_prefix(tmp_path):
    torch.manual_seed(1)
    official = ref.TGraphHead(D, H1, H2)
    ckpt = {f"{tt.OFFICIAL_PREFIX}{k}": v for k, v in official.state_dict().items()}
    ckpt["module.backbone.conv1.weight"] = torch.zeros(2, 2)
    head = tt.TGraphHead(D, H1, H2, repr="pair-t")
    head.load_official(ckpt)
    for name, p in official.state_dict().items():
        assert torch.equal(head.state_dict()[name], p)

    path = tmp_path / "ckpt.pt"
    torch.save({"state_dict": ckpt}, path)
    loaded = tt.TGraphHead.from_official(str(path), repr="relative-t")
    assert (loaded.feature_dim, loaded.hidden1, loaded.hidden2) == (D, H1, H2)
    assert loaded.repr == "relative-t"
    for name, p in official.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], p)
    # The representation is never guessed.
    with pytest.raises(TypeError):
        tt.TGraphHead.from_official(ckpt)
    with pytest.raises(KeyError, match="no key starts with"):
        head.load_official(official.state_dict())


def test_engine_optimizer_state_dict_round_trip():
    torch.manual_seed(2)
    head = tt.TGraphHead(D, H1, H2, repr="pair-t", optimizer="engine")
    features, targets, mask = batch(RAGGED, "pair-t")
    head(features, RAGGED, targets, mask)  # one engine step
    trained = {k: v.clone() for k, v in head.state_dict().items()}
    other = tt.TGraphHead(D, H1, H2, repr="pair-t", optimizer="engine")
    other.load_state_dict(trained, strict=True)
    other.eval()
    head.eval()
    with torch.no_grad():
        assert float(other(features, RAGGED, targets, mask)) == float(head(features, RAGGED, targets, mask))
