"""PyTorch reference of the T-Graph head, its pair rows and its loss (shared by the tgraph scripts).

This module is the PyTorch side of `tgraph`'s contract (docs/spec.md §1, §3, §4):

* ``TGraphHead`` is a plain ``nn.Module`` with the official module structure, so its
  ``state_dict`` names are exactly the ones a tgraph checkpoint uses
  (``embed_feature.*``, ``block1.1.*``, ``block1.3.*``, ``block2.1.*``, ``block2.3.*``,
  ``decode.1.*``).
* ``row_indices`` / ``predict`` build the pair rows of a ragged batch in the official order
  (``for j in 1..n: for i in 0..j: (i, j)``); pair-t gives two rows per pair, ``2p`` for
  ``[f_i; f_j]`` and ``2p+1`` for ``[f_j; f_i]``, both plus ``e3``.
* ``tgraph_loss`` is the per-sequence weighted L1 loss (``mean`` and ``sum``).
* ``write_safetensors`` writes a safetensors file byte-deterministically (sorted metadata and
  tensor names, 8-byte aligned data), which the ``safetensors`` package does not guarantee
  for its metadata map.

It is imported by ``tests/fixtures/make_fixtures.py``, ``scripts/pytorch_interop.py`` and
``benches/pytorch_step.py``. Requirements: a CPU build of PyTorch >= 2.0 with the
``safetensors`` and ``numpy`` packages (``pip install torch safetensors numpy``).
"""

from __future__ import annotations

import json
import struct
from typing import Dict, List, Sequence, Tuple

import torch
from torch import nn

REPRS = ("pair-t", "relative-t")
REDUCTIONS = ("mean", "sum")

#: The head's parameter names, in module order.
PARAM_NAMES = (
    "embed_feature.weight",
    "embed_feature.bias",
    "block1.1.weight",
    "block1.1.bias",
    "block1.3.weight",
    "block1.3.bias",
    "block2.1.weight",
    "block2.1.bias",
    "block2.3.weight",
    "block2.3.bias",
    "decode.1.weight",
    "decode.1.bias",
)


class TGraphHead(nn.Module):
    """The T-Graph head: six linear layers on a pair row ``[f_a; f_b]`` of length ``2D``."""

    def __init__(self, feature_dim: int, hidden1: int = 1024, hidden2: int = 512,
                 negative_slope: float = 0.01):
        super().__init__()
        self.feature_dim = feature_dim
        self.negative_slope = negative_slope
        self.embed_feature = nn.Linear(2 * feature_dim, hidden1)
        self.block1 = nn.Sequential(
            nn.LeakyReLU(negative_slope),
            nn.Linear(hidden1, hidden1),
            nn.LeakyReLU(negative_slope),
            nn.Linear(hidden1, hidden2),
        )
        self.block2 = nn.Sequential(
            nn.LeakyReLU(negative_slope),
            nn.Linear(hidden2, hidden2),
            nn.LeakyReLU(negative_slope),
            nn.Linear(hidden2, hidden2),
        )
        self.decode = nn.Sequential(
            nn.LeakyReLU(negative_slope),
            nn.Linear(hidden2, 3),
        )

    def forward_from_embedding(self, e: torch.Tensor) -> torch.Tensor:
        """Everything after the first linear layer (used by the factorised path)."""
        h = self.block1(e)
        h = h + self.block2(h)
        return self.decode(h)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_from_embedding(self.embed_feature(x))


def head_sizes(state: Dict[str, torch.Tensor]) -> Tuple[int, int, int]:
    """(D, H1, H2) read off the parameter shapes of a head state dict."""
    w0 = state["embed_feature.weight"]
    w2 = state["block1.3.weight"]
    if w0.dim() != 2 or w0.shape[1] % 2 != 0:
        raise ValueError(f"embed_feature.weight must be [H1, 2D], got {list(w0.shape)}")
    return w0.shape[1] // 2, w0.shape[0], w2.shape[0]


def check_offsets(offsets: Sequence[int], num_cameras: int) -> List[int]:
    """Validates CSR offsets (start 0, steps >= 2, end at the camera count)."""
    offs = [int(o) for o in offsets]
    if len(offs) < 2 or offs[0] != 0 or offs[-1] != num_cameras:
        raise ValueError(f"offsets {offs} must start at 0 and end at the camera count {num_cameras}")
    for s in range(len(offs) - 1):
        if offs[s + 1] - offs[s] < 2:
            raise ValueError(f"sequence {s} has {offs[s + 1] - offs[s]} cameras; need n >= 2")
    return offs


def num_pairs(n: int) -> int:
    return n * (n - 1) // 2


def rows_per_pair(repr_: str) -> int:
    if repr_ not in REPRS:
        raise ValueError(f"unknown representation {repr_!r} (expected one of {REPRS})")
    return 2 if repr_ == "pair-t" else 1


def pair_indices(offsets: Sequence[int]) -> Tuple[List[int], List[int]]:
    """Global camera indices (i, j) of every pair, sequences in order, official pair order."""
    first, second = [], []
    for s in range(len(offsets) - 1):
        base, n = offsets[s], offsets[s + 1] - offsets[s]
        for j in range(1, n):
            for i in range(j):
                first.append(base + i)
                second.append(base + j)
    return first, second


def row_indices(offsets: Sequence[int], repr_: str) -> Tuple[torch.Tensor, torch.Tensor]:
    """Camera indices (a, b) of every loss row: row = MLP([f_a; f_b]) (+ e3 for pair-t)."""
    first, second = pair_indices(offsets)
    if rows_per_pair(repr_) == 1:
        a, b = first, second
    else:
        a, b = [], []
        for i, j in zip(first, second):
            a += [i, j]
            b += [j, i]
    return torch.tensor(a, dtype=torch.int64), torch.tensor(b, dtype=torch.int64)


def rows_of_sequences(offsets: Sequence[int], repr_: str) -> List[int]:
    """r_s, the number of loss rows of each sequence."""
    k = rows_per_pair(repr_)
    return [k * num_pairs(offsets[s + 1] - offsets[s]) for s in range(len(offsets) - 1)]


def add_e3(pred: torch.Tensor, repr_: str) -> torch.Tensor:
    if repr_ != "pair-t":
        return pred
    e3 = torch.zeros(3, dtype=pred.dtype, device=pred.device)
    e3[2] = 1.0
    return pred + e3


def predict(head: TGraphHead, features: torch.Tensor, offsets: Sequence[int], repr_: str) -> torch.Tensor:
    """Prediction rows [R, 3] of a ragged batch (naive path: gather + concatenate + MLP)."""
    a, b = row_indices(offsets, repr_)
    x = torch.cat([features.index_select(0, a), features.index_select(0, b)], dim=1)
    return add_e3(head(x), repr_)


def row_weights(offsets: Sequence[int], repr_: str, reduction: str, dtype=torch.float32) -> torch.Tensor:
    """w [R] such that the loss is sum_r w_r * sum_xyz |pred - target| * mask_r (docs/spec.md §4).

    k_s = n_s / P_s (relative-t) or n_s / (2 P_s) (pair-t), i.e. n_s / r_s.
    mean: w = k_s / (3 r_s B); sum: w = k_s.
    """
    if reduction not in REDUCTIONS:
        raise ValueError(f"unknown reduction {reduction!r} (expected one of {REDUCTIONS})")
    num_seq = len(offsets) - 1
    w: List[float] = []
    for s, r in enumerate(rows_of_sequences(offsets, repr_)):
        k = (offsets[s + 1] - offsets[s]) / r
        w += [k / (3.0 * r * num_seq) if reduction == "mean" else k] * r
    return torch.tensor(w, dtype=dtype)


def tgraph_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                offsets: Sequence[int], repr_: str, reduction: str) -> torch.Tensor:
    """The T-Graph L1 loss with per-sequence weights; autograd gives sign(pred - target) * mask * w."""
    w = row_weights(offsets, repr_, reduction, dtype=pred.dtype).to(pred.device)
    per_row = ((pred - target).abs() * mask.unsqueeze(1)).sum(dim=1)
    return (per_row * w).sum()


# ---------------------------------------------------------------------------------------------
# safetensors I/O
# ---------------------------------------------------------------------------------------------

_DTYPES = {
    torch.float64: ("F64", 8),
    torch.float32: ("F32", 4),
    torch.int64: ("I64", 8),
    torch.int32: ("I32", 4),
}


def write_safetensors(path: str, tensors: Dict[str, torch.Tensor], metadata: Dict[str, str]) -> None:
    """Writes a safetensors file deterministically.

    Layout: u64 little-endian header length, the JSON header (``__metadata__`` first with its
    keys sorted, then tensors), padded with spaces to a multiple of 8, then the raw
    little-endian data. Tensors are stored 8-byte types first, then 4-byte types, each group
    by name, so every tensor's data stays aligned to its element size.
    """
    order = sorted(tensors, key=lambda name: (-_DTYPES[tensors[name].dtype][1], name))
    header: Dict[str, object] = {}
    if metadata:
        header["__metadata__"] = {k: str(metadata[k]) for k in sorted(metadata)}
    blobs, pos = [], 0
    for name in order:
        t = tensors[name].detach().cpu().contiguous()
        tag, _ = _DTYPES[t.dtype]
        raw = t.numpy().astype(t.numpy().dtype.newbyteorder("<"), copy=False).tobytes()
        header[name] = {"dtype": tag, "shape": list(t.shape), "data_offsets": [pos, pos + len(raw)]}
        blobs.append(raw)
        pos += len(raw)
    text = json.dumps(header, separators=(",", ":")).encode("utf-8")
    text += b" " * ((-len(text)) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for raw in blobs:
            f.write(raw)


def read_safetensors(path: str) -> Tuple[Dict[str, torch.Tensor], Dict[str, str]]:
    """All tensors and the metadata map of a safetensors file."""
    from safetensors import safe_open

    with safe_open(path, framework="pt") as f:
        meta = dict(f.metadata() or {})
        tensors = {name: f.get_tensor(name) for name in f.keys()}
    return tensors, meta
