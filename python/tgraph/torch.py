"""The T-Graph head as a ``torch.nn.Module`` whose forward and backward run on tgraph's engine.

``TGraphHead`` has the official module structure (``embed_feature``, ``block1``, ``block2``,
``decode``), so its parameters are ordinary ``nn.Parameter``s under the official names and
its ``state_dict`` is exactly an official one: the user's optimizer, LR scheduler,
``GradScaler``, ``load_state_dict(strict=True)`` and ``DistributedDataParallel`` treat it like
any module. ``forward(features, offsets, targets, mask)`` returns the T-Graph loss; its
backward gives ``features.grad`` and the parameters' ``.grad``, all computed on the GPU by the
engine (the PyTorch layers are never run).

What crosses the host each step: the features ``[N, D]`` go to the engine and dL/dfeatures
``[N, D]`` plus the parameter gradients come back, as float32 host copies; the parameters are
uploaded only when they changed (after an optimizer step or a ``load_state_dict``). With
``optimizer="engine"`` the engine's fused AdamW owns the parameters and only the features
and their gradient cross.
"""

from __future__ import annotations

from typing import Any, Dict, Iterable, List, Mapping, Optional, Tuple, Union

import numpy as np
import torch
from torch import nn

from . import REDUCTIONS, REPRS, TGraphError, _tgraph, offsets_list

__all__ = ["TGraphHead", "OFFICIAL_PREFIX", "FEATURE_DTYPES", "official_state_dict", "head_sizes"]

#: Where the head sits in the official training checkpoints' ``state_dict``.
OFFICIAL_PREFIX = "module.translation_regressor_graph."

OptimizerChoice = Optional[str]


def _float32_host(name: str, x: Any) -> np.ndarray:
    """A contiguous float32 host copy of a float tensor or array (targets, mask)."""
    if isinstance(x, torch.Tensor):
        if not x.is_floating_point():
            raise TypeError(f"{name} must be a float tensor, got {x.dtype}")
        return x.detach().to("cpu", torch.float32).contiguous().numpy()
    a = np.asarray(x)
    if a.dtype.kind != "f":
        raise TypeError(f"{name} must be a float array, got {a.dtype}")
    return np.ascontiguousarray(a, dtype=np.float32)


#: Feature dtypes the head accepts: float32, and the two autocast dtypes, which widen to
#: float32 exactly. float64 is refused: the engine computes in float32, and a silent
#: narrowing would hand a float64 caller float32 results as if they were float64 ones.
FEATURE_DTYPES = (torch.float32, torch.float16, torch.bfloat16)


def _features_host(features: Any) -> np.ndarray:
    """The features as a contiguous float32 host copy (float16 / bfloat16 widened exactly)."""
    if not isinstance(features, torch.Tensor):
        raise TypeError(f"features must be a torch.Tensor, got {type(features).__name__}")
    if features.dtype not in FEATURE_DTYPES:
        raise TypeError(f"features must be float32, float16 or bfloat16 [N, D] (the engine "
                        f"computes in float32; cast with .float()), got {features.dtype}")
    return features.detach().to("cpu", torch.float32).contiguous().numpy()


def official_state_dict(state: Mapping[str, torch.Tensor],
                        prefix: str = OFFICIAL_PREFIX) -> Dict[str, torch.Tensor]:
    """The head's entries of a bigger ``state_dict`` (an official training checkpoint keeps
    them under ``module.translation_regressor_graph.``), with the prefix removed."""
    out = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    if not out:
        sample = ", ".join(list(state)[:5])
        raise KeyError(f"no key starts with {prefix!r} (first keys: {sample})")
    return out


def head_sizes(state: Mapping[str, torch.Tensor]) -> Tuple[int, int, int]:
    """``(D, H1, H2)`` read off the shapes of a head ``state_dict``."""
    w0, w2 = state["embed_feature.weight"], state["block1.3.weight"]
    if w0.dim() != 2 or w0.shape[1] % 2 != 0 or w2.dim() != 2:
        raise ValueError(f"embed_feature.weight {list(w0.shape)} / block1.3.weight {list(w2.shape)} "
                         "are not [H1, 2D] / [H2, H1]")
    return int(w0.shape[1]) // 2, int(w0.shape[0]), int(w2.shape[0])


class _EngineLoss(torch.autograd.Function):
    """loss = T-Graph(features; params); backward hands back the engine's gradients times the
    upstream gradient (so a GradScaler's scale reaches them like any loss's), each in the dtype
    of its input: dL/dfeatures in the features' (float16 / bfloat16 under autocast), the
    parameters' in theirs (float32)."""

    @staticmethod
    def forward(ctx, head: "TGraphHead", offsets: List[int], targets: np.ndarray,
                mask: np.ndarray, train_step: bool, want_df: bool, features: torch.Tensor,
                *params: torch.Tensor) -> torch.Tensor:
        f = _features_host(features)
        grads = None
        if train_step:
            loss, df = head._engine.step(f, offsets, targets, mask, want_df)
            head._engine_dirty = True
        else:
            loss, df, grads = head._engine.gradients(f, offsets, targets, mask)
        ctx.df = df
        ctx.grads = grads
        ctx.feature_like = (features.device, features.dtype)
        ctx.param_like = [(p.device, p.dtype) for p in params]
        return torch.tensor(loss, dtype=torch.float32, device=features.device)

    @staticmethod
    def backward(ctx, grad_loss: torch.Tensor):
        g = float(grad_loss)
        df = None
        if ctx.needs_input_grad[6] and ctx.df is not None:
            dev, dt = ctx.feature_like
            df = torch.from_numpy(ctx.df * np.float32(g)).to(device=dev, dtype=dt)
        grads: List[Optional[torch.Tensor]] = []
        for k, (dev, dt) in enumerate(ctx.param_like):
            if ctx.grads is not None and ctx.needs_input_grad[7 + k]:
                grads.append(torch.from_numpy(ctx.grads[k] * np.float32(g)).to(device=dev, dtype=dt))
            else:
                grads.append(None)
        ctx.df = ctx.grads = None
        return (None, None, None, None, None, None, df, *grads)


class TGraphHead(nn.Module):
    """The T-Graph head (six linear layers on pair rows ``[f_a; f_b]``), trained on the engine.

    Args:
        dim: per-camera feature dim D (official 2096).
        h1, h2: hidden sizes (official 1024, 512).
        repr: ``"pair-t"`` or ``"relative-t"``: what the targets hold. Always explicit when
            loading a checkpoint: a state_dict does not say which one it was trained for.
        reduction: ``"mean"`` or ``"sum"`` (SPEC §4).
        negative_slope: of the LeakyReLUs.
        adapter: ``None`` (``WGPU_ADAPTER_NAME``, else the best adapter), an adapter name
            substring or an index into :func:`tgraph.adapters`.
        optimizer: ``None`` (default): the user's optimizer owns the ``nn.Parameter``s and
            backward fills their ``.grad``. ``"engine"``: the engine's fused AdamW updates the
            head inside ``forward`` (in training mode with grad enabled), the parameters are
            not trainable from PyTorch and come back from the GPU only for ``state_dict()`` or
            :meth:`sync_parameters`.
        lr, betas, eps, weight_decay: the engine optimizer's AdamW settings (``"engine"`` only).

    The parameters start with ``nn.Linear``'s default initialisation (seeded by
    ``torch.manual_seed``, like the official module).
    """

    def __init__(self, dim: int, h1: int = 1024, h2: int = 512, repr: str = "pair-t",
                 reduction: str = "mean", negative_slope: float = 0.01,
                 adapter: Union[None, str, int] = None, optimizer: OptimizerChoice = None,
                 lr: float = 1e-3, betas: Tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
                 weight_decay: float = 0.01):
        super().__init__()
        if repr not in REPRS:
            raise ValueError(f"unknown representation {repr!r} (expected one of {REPRS})")
        if reduction not in REDUCTIONS:
            raise ValueError(f"unknown reduction {reduction!r} (expected one of {REDUCTIONS})")
        if optimizer not in (None, "engine"):
            raise ValueError(f"optimizer must be None or 'engine', got {optimizer!r}")
        self.feature_dim, self.hidden1, self.hidden2 = int(dim), int(h1), int(h2)
        self.repr, self.reduction, self.negative_slope = repr, reduction, float(negative_slope)
        self.optimizer = optimizer
        self.embed_feature = nn.Linear(2 * self.feature_dim, self.hidden1)
        self.block1 = nn.Sequential(nn.LeakyReLU(negative_slope), nn.Linear(self.hidden1, self.hidden1),
                                    nn.LeakyReLU(negative_slope), nn.Linear(self.hidden1, self.hidden2))
        self.block2 = nn.Sequential(nn.LeakyReLU(negative_slope), nn.Linear(self.hidden2, self.hidden2),
                                    nn.LeakyReLU(negative_slope), nn.Linear(self.hidden2, self.hidden2))
        self.decode = nn.Sequential(nn.LeakyReLU(negative_slope), nn.Linear(self.hidden2, 3))
        # Not a submodule or buffer: nothing of the engine appears in the state_dict.
        self._engine = _tgraph.Head(self.feature_dim, self.hidden1, self.hidden2, repr, reduction,
                                    self.negative_slope, adapter)
        self._names = [name for name, _ in self._engine.param_specs()]
        own = [name for name, _ in self.named_parameters()]
        if own != self._names:
            raise RuntimeError(f"parameter names {own} differ from the engine's {self._names}")
        self._uploaded: Optional[tuple] = None
        self._engine_dirty = False
        if optimizer == "engine":
            for p in self.parameters():
                p.requires_grad_(False)
            self._engine.set_adamw(lr, betas[0], betas[1], eps, weight_decay)

    # -- parameters between PyTorch and the engine ---------------------------------------------

    def _param_list(self) -> List[nn.Parameter]:
        return [p for _, p in self.named_parameters()]

    def _param_key(self) -> tuple:
        # Every in-place change (optimizer step, load_state_dict, DDP's broadcast) bumps a
        # tensor's version; a new tensor has a new storage.
        return tuple((p.data_ptr(), p._version, p.device, p.dtype) for p in self._param_list())

    def _upload_if_changed(self) -> bool:
        """Uploads the parameters if they changed since the last upload; True if it did."""
        key = self._param_key()
        if key == self._uploaded:
            return False
        values = {name: p.detach().to("cpu", torch.float32).contiguous().numpy()
                  for name, p in self.named_parameters()}
        self._engine.set_params(values)
        self._uploaded = key
        self._engine_dirty = False
        return True

    def sync_parameters(self) -> None:
        """Copies the engine's parameters into the ``nn.Parameter``s (``optimizer="engine"``:
        after training steps; ``state_dict()`` calls it)."""
        if self._engine_dirty:
            values = self._engine.get_params()
            with torch.no_grad():
                for name, p in self.named_parameters():
                    p.copy_(torch.from_numpy(values[name]))
            self._uploaded = self._param_key()
            self._engine_dirty = False

    def state_dict(self, *args, **kwargs):
        if self.optimizer == "engine":
            self.sync_parameters()
        return super().state_dict(*args, **kwargs)

    def set_engine_lr(self, lr: float, betas: Tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
                      weight_decay: float = 0.01) -> None:
        """Changes the engine optimizer's AdamW settings (a learning-rate schedule)."""
        self._engine.set_adamw(lr, betas[0], betas[1], eps, weight_decay)

    def load_official(self, state: Union[str, Mapping[str, torch.Tensor]],
                      prefix: str = OFFICIAL_PREFIX, strict: bool = True):
        """Loads the head's parameters from an official checkpoint (a ``state_dict``, or a
        path that ``torch.load`` reads) where they sit under ``prefix``. The representation is
        this module's ``repr``: a checkpoint does not record it, so choose it when building
        the module."""
        if isinstance(state, (str, bytes)) or hasattr(state, "__fspath__"):
            state = torch.load(state, map_location="cpu", weights_only=True)
            if isinstance(state, Mapping) and "state_dict" in state and isinstance(state["state_dict"], Mapping):
                state = state["state_dict"]
        return self.load_state_dict(official_state_dict(state, prefix), strict=strict)

    @classmethod
    def from_official(cls, state: Union[str, Mapping[str, torch.Tensor]], *, repr: str,
                      prefix: str = OFFICIAL_PREFIX, **kwargs) -> "TGraphHead":
        """A head sized and loaded from an official checkpoint. ``repr`` is required: the
        checkpoint cannot tell pair-t from relative-t, and a guess would silently train the
        wrong targets."""
        if isinstance(state, (str, bytes)) or hasattr(state, "__fspath__"):
            state = torch.load(state, map_location="cpu", weights_only=True)
            if isinstance(state, Mapping) and "state_dict" in state and isinstance(state["state_dict"], Mapping):
                state = state["state_dict"]
        sub = official_state_dict(state, prefix) if prefix else dict(state)
        d, h1, h2 = head_sizes(sub)
        head = cls(d, h1, h2, repr=repr, **kwargs)
        head.load_state_dict(sub, strict=True)
        return head

    # -- the loss ----------------------------------------------------------------------------

    @property
    def adapter(self) -> str:
        """``name (backend)`` of the adapter the engine runs on."""
        return self._engine.adapter

    def num_rows(self, offsets: Any) -> int:
        """Loss rows R of a batch layout (P per pair-t pair twice, once for relative-t)."""
        return self._engine.num_rows(offsets_list(offsets))

    def forward(self, features: torch.Tensor, offsets: Any, targets: Any, mask: Any) -> torch.Tensor:
        """The T-Graph loss (a 0-d float32 tensor on ``features.device``) of camera features
        ``[N, D]`` (float32, or float16 / bfloat16 as autocast makes them), CSR ``offsets``
        ``[B + 1]``, ``targets`` ``[R, 3]`` and ``mask`` ``[R]`` in the row order of
        :func:`tgraph.build_targets`.

        Mixed precision: the engine computes in float32 from the features widened to float32
        (exactly), and the parameters stay float32 (AMP's master weights); ``features.grad``
        comes back in the features' dtype, the parameters' ``.grad`` in float32, both times the
        upstream gradient (a ``GradScaler``'s scale). No autocast region changes any of that."""
        offs = offsets_list(offsets)
        t = _float32_host("targets", targets)
        m = _float32_host("mask", mask)
        grad_on = torch.is_grad_enabled()
        want_df = grad_on and isinstance(features, torch.Tensor) and features.requires_grad
        params = self._param_list()
        train_step = self.optimizer == "engine" and self.training and grad_on
        # After engine steps PyTorch's copy is stale but unchanged, so nothing is uploaded; a
        # load_state_dict (or an optimizer step, without "engine") changes it and uploads.
        self._upload_if_changed()
        return _EngineLoss.apply(self, offs, t, m, train_step, want_df, features, *params)

    @torch.no_grad()
    def predict(self, features: torch.Tensor, offsets: Any) -> torch.Tensor:
        """Pairwise translations ``[R, 3]`` (float32; pair-t rows include the + e3) of features
        of any :data:`FEATURE_DTYPES` dtype."""
        self._upload_if_changed()
        y = self._engine.predict(_features_host(features), offsets_list(offsets))
        return torch.from_numpy(y).to(features.device)

    def extra_repr(self) -> str:
        return (f"dim={self.feature_dim}, h1={self.hidden1}, h2={self.hidden2}, repr={self.repr!r}, "
                f"reduction={self.reduction!r}, optimizer={self.optimizer!r}, adapter={self.adapter!r}")
