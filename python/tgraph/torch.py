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

import warnings
from typing import Any, Dict, Iterable, List, Mapping, Optional, Tuple, Union

import numpy as np
import torch
from torch import nn

from . import REDUCTIONS, REPRS, TGraphError, _tgraph, offsets_list
from . import adapters as tgraph_adapters

__all__ = ["TGraphHead", "OFFICIAL_PREFIX", "FEATURE_DTYPES", "official_state_dict", "head_sizes", "pack",
           "ENGINE_OPTIMIZER_PREFIX", "adapter_for_cuda"]

#: Where ``state_dict()`` keeps the engine optimizer's AdamW state (``optimizer="engine"``
#: only; the default mode's ``state_dict`` is exactly an official one).
ENGINE_OPTIMIZER_PREFIX = "_engine_optimizer."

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


def _mask_host(mask: Any) -> np.ndarray:
    """The mask as a contiguous float32 host copy: bool, integer (0/1) or float values."""
    if isinstance(mask, torch.Tensor):
        if mask.is_complex():
            raise TypeError(f"mask must be a bool, integer or float tensor, got {mask.dtype}")
        return mask.detach().to("cpu", torch.float32).contiguous().numpy()
    a = np.asarray(mask)
    if a.dtype.kind not in "fbiu":
        raise TypeError(f"mask must be a bool, integer or float array, got {a.dtype}")
    return np.ascontiguousarray(a, dtype=np.float32)


def _pci(text: str) -> Optional[Tuple[int, int, int]]:
    """(domain, bus, device) of a PCI bus id ``[domain:]bus:device[.function]`` (hex)."""
    parts = text.strip().split(":")
    try:
        if len(parts) == 3:
            return int(parts[0], 16), int(parts[1], 16), int(parts[2].split(".")[0], 16)
        if len(parts) == 2:
            return 0, int(parts[0], 16), int(parts[1].split(".")[0], 16)
    except ValueError:
        pass
    return None


def adapter_for_cuda(device: Union[int, str, torch.device, None] = None) -> int:
    """The index in :func:`tgraph.adapters` of the wgpu adapter on the same physical GPU as a
    CUDA device (an index, ``"cuda:1"``, a ``torch.device``; default the current one), matched
    by PCI bus id. Raises :class:`tgraph.TGraphError` naming both sides when no adapter
    reports that id (a container without the GPU's Vulkan driver, a backend that reports no
    PCI id)."""
    if device is None:
        index = torch.cuda.current_device()
    elif isinstance(device, int):
        index = device
    else:
        dev = torch.device(device)
        if dev.type != "cuda":
            raise ValueError(f"adapter_for_cuda: {dev} is not a CUDA device")
        index = dev.index if dev.index is not None else torch.cuda.current_device()
    props = torch.cuda.get_device_properties(index)
    want = (int(props.pci_domain_id), int(props.pci_bus_id), int(props.pci_device_id))
    listed = tgraph_adapters()
    for k, a in enumerate(listed):
        if _pci(a.get("pci_bus_id", "")) == want:
            return k
    have = "; ".join(f"#{k} {a['name']} ({a['backend']}) PCI {a.get('pci_bus_id') or 'none'}"
                     for k, a in enumerate(listed))
    raise TGraphError(f"no wgpu adapter on the GPU of cuda:{index} ({props.name}, PCI "
                      f"{want[0]:04x}:{want[1]:02x}:{want[2]:02x}); adapters: {have or 'none'} "
                      "(see docs/python.md#the-right-gpu)")


def pack(features: torch.Tensor, valid: Any) -> Tuple[torch.Tensor, torch.Tensor]:
    """Padded features ``[B, n_max, D]`` and their validity ``[B, n_max]`` (bool; each row's
    valid views first, as a padded batch holds them) as the head's packed layout: features
    ``[N, D]`` of the valid views in order, and CSR ``offsets`` ``[B + 1]`` (int64). The packing
    is a gather, so gradients flow back into the padded tensor (zero at the padding)."""
    if not isinstance(features, torch.Tensor) or features.dim() != 3:
        shape = list(features.shape) if isinstance(features, torch.Tensor) else type(features).__name__
        raise ValueError(f"pack: features must be a [B, n_max, D] tensor, got {shape}")
    v = torch.as_tensor(valid, device=features.device)
    if v.dtype != torch.bool:
        v = v != 0
    if list(v.shape) != list(features.shape[:2]):
        raise ValueError(f"pack: valid must be [B, n_max] = {list(features.shape[:2])}, got {list(v.shape)}")
    counts = v.sum(dim=1)
    # Valid views first in every row: then position k is valid exactly when k < count.
    first = torch.arange(v.shape[1], device=v.device).unsqueeze(0) < counts.unsqueeze(1)
    if not torch.equal(first, v):
        raise ValueError("pack: each row's valid views must come first (padding at the end)")
    offsets = torch.zeros(v.shape[0] + 1, dtype=torch.int64)
    offsets[1:] = torch.cumsum(counts.to("cpu", torch.int64), dim=0)
    return features[v], offsets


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
    them under ``module.translation_regressor_graph.``), with the prefix removed, and without
    the engine optimizer's state (``optimizer="engine"``), which the official module has not."""
    out = {k[len(prefix):]: v for k, v in state.items()
           if k.startswith(prefix) and not k[len(prefix):].startswith(ENGINE_OPTIMIZER_PREFIX)}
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
        device: a CUDA device (``torch.device``, ``"cuda:1"`` or an index) instead of
            ``adapter``: the engine runs on the wgpu adapter of the same physical GPU
            (:func:`adapter_for_cuda`, by PCI bus id) and the parameters are moved there.
        optimizer: ``None`` (default): the user's optimizer owns the ``nn.Parameter``s and
            backward fills their ``.grad``. ``"engine"``: the engine's fused AdamW updates the
            head inside ``forward`` (in training mode with grad enabled), the parameters are
            not trainable from PyTorch and come back from the GPU only for ``state_dict()`` or
            :meth:`sync_parameters`.
        lr, betas, eps, weight_decay: the engine optimizer's AdamW settings (``"engine"`` only).
            With ``"engine"`` the ``state_dict`` also holds the optimizer's state (step count
            and moments under ``_engine_optimizer.``), so a resumed run continues exactly.

    ``copy.deepcopy`` and pickling rebuild the engine from the module's settings and its
    ``state_dict`` (EMA, ``AveragedModel``, checkpoints of the whole model). ``.to(device)``
    moves the ``nn.Parameter``s only; the engine stays on its adapter (wgpu cannot share CUDA
    memory), and inputs and gradients follow the features' device.

    The parameters start with ``nn.Linear``'s default initialisation (seeded by
    ``torch.manual_seed``, like the official module).
    """

    def __init__(self, dim: int, h1: int = 1024, h2: int = 512, repr: str = "pair-t",
                 reduction: str = "mean", negative_slope: float = 0.01,
                 adapter: Union[None, str, int] = None, optimizer: OptimizerChoice = None,
                 lr: float = 1e-3, betas: Tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
                 weight_decay: float = 0.01, device: Union[None, int, str, torch.device] = None):
        super().__init__()
        if device is not None:
            if adapter is not None:
                raise ValueError("give adapter or device, not both")
            adapter = adapter_for_cuda(device)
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
        self._adapter_choice = adapter
        self._adamw = {"lr": float(lr), "betas": (float(betas[0]), float(betas[1])), "eps": float(eps),
                       "weight_decay": float(weight_decay)}
        self._engine = _tgraph.Head(self.feature_dim, self.hidden1, self.hidden2, repr, reduction,
                                    self.negative_slope, adapter)
        _warn_if_cpu_fallback(self._engine)
        self._names = [name for name, _ in self._engine.param_specs()]
        own = [name for name, _ in self.named_parameters()]
        if own != self._names:
            raise RuntimeError(f"parameter names {own} differ from the engine's {self._names}")
        self._uploaded: Optional[tuple] = None
        self._engine_dirty = False
        if optimizer == "engine":
            for p in self.parameters():
                p.requires_grad_(False)
            self._apply_adamw()
        self._register_state_dict_hook(_add_engine_optimizer_state)
        self._register_load_state_dict_pre_hook(_take_engine_optimizer_state, with_module=True)
        self.register_load_state_dict_post_hook(_restore_engine_optimizer_state)
        self._pending_optimizer_state = None
        if device is not None:
            self.to(torch.device("cuda", device) if isinstance(device, int) else device)

    def _apply_adamw(self, a: Optional[Dict[str, Any]] = None) -> None:
        """Hands AdamW settings (default: this head's) to the engine, which validates them."""
        a = self._adamw if a is None else a
        self._engine.set_adamw(a["lr"], a["betas"][0], a["betas"][1], a["eps"], a["weight_decay"])

    # -- copies --------------------------------------------------------------------------------

    def __getstate__(self):
        # The engine is a GPU object: a copy rebuilds its own from the settings, the parameters
        # (already in the state) and, with the engine optimizer, that optimizer's state.
        if self.optimizer == "engine":
            self.sync_parameters()
        state = self.__dict__.copy()
        del state["_engine"]
        state["_uploaded"] = None
        state["_engine_dirty"] = False
        state["_engine_optimizer_state"] = self._engine.optimizer_state() if self.optimizer == "engine" else None
        return state

    def __setstate__(self, state):
        opt_state = state.pop("_engine_optimizer_state", None)
        super().__setstate__(state)
        self._engine = _tgraph.Head(self.feature_dim, self.hidden1, self.hidden2, self.repr, self.reduction,
                                    self.negative_slope, self._adapter_choice)
        if self.optimizer == "engine":
            self._apply_adamw()
            self._upload_if_changed()
            if opt_state is not None:
                self._engine.set_optimizer_state(*opt_state)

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

    def official_state(self) -> Dict[str, torch.Tensor]:
        """The twelve official tensors alone (``state_dict()`` without the engine optimizer's
        state): what the official PyTorch module loads with ``strict=True``."""
        return official_state_dict(self.state_dict(), prefix="")

    def set_engine_lr(self, lr: float) -> None:
        """Changes the engine optimizer's learning rate (a schedule); betas, eps and weight
        decay stay as they are."""
        self.set_engine_adamw(lr=lr)

    def set_engine_adamw(self, lr: Optional[float] = None, betas: Optional[Tuple[float, float]] = None,
                         eps: Optional[float] = None, weight_decay: Optional[float] = None) -> None:
        """Changes the engine optimizer's AdamW settings that are given; the others stay."""
        new = dict(self._adamw)
        if lr is not None:
            new["lr"] = float(lr)
        if betas is not None:
            new["betas"] = (float(betas[0]), float(betas[1]))
        if eps is not None:
            new["eps"] = float(eps)
        if weight_decay is not None:
            new["weight_decay"] = float(weight_decay)
        self._apply_adamw(new)  # first: settings the engine refuses leave the head's as they were
        self._adamw = new

    @property
    def engine_adamw(self) -> Dict[str, Any]:
        """The engine optimizer's AdamW settings: ``lr``, ``betas``, ``eps``, ``weight_decay``."""
        return dict(self._adamw)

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
        m = _mask_host(mask)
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


_CPU_FALLBACK_WARNED = False


def _warn_if_cpu_fallback(engine: Any) -> None:
    """Warns once per process when CUDA is there but the engine took a CPU adapter."""
    global _CPU_FALLBACK_WARNED
    if _CPU_FALLBACK_WARNED or engine.device_type != "Cpu" or not torch.cuda.is_available():
        return
    _CPU_FALLBACK_WARNED = True
    warnings.warn(
        f"tgraph runs on a CPU adapter ({engine.adapter}) although CUDA is available: the engine "
        "found no Vulkan driver for the GPU, so it is 10-100x slower. In a container this is "
        "usually a missing NVIDIA Vulkan ICD: run with NVIDIA_DRIVER_CAPABILITIES=all (or "
        "graphics,compute,utility) so nvidia_icd.json is mounted, check with `tgraph adapters` "
        "(or tgraph.adapters()), and see docs/python.md#the-right-gpu.",
        RuntimeWarning, stacklevel=3)


def _add_engine_optimizer_state(module: "TGraphHead", state: Dict[str, Any], prefix: str, local_metadata):
    """state_dict hook: with the engine optimizer, its step count and moments."""
    if getattr(module, "optimizer", None) != "engine":
        return state
    step, m, v = module._engine.optimizer_state()
    state[prefix + ENGINE_OPTIMIZER_PREFIX + "step"] = torch.tensor(step, dtype=torch.int64)
    for name, a in m.items():
        state[prefix + ENGINE_OPTIMIZER_PREFIX + "exp_avg." + name] = torch.from_numpy(a)
    for name, a in v.items():
        state[prefix + ENGINE_OPTIMIZER_PREFIX + "exp_avg_sq." + name] = torch.from_numpy(a)
    return state


def _take_engine_optimizer_state(module: "TGraphHead", state: Dict[str, Any], prefix: str, local_metadata,
                                 strict, missing_keys, unexpected_keys, error_msgs):
    """load_state_dict pre-hook: takes the engine optimizer's entries out of ``state`` (so
    strict loading sees only the official ones) and restores them once the parameters are in."""
    key = prefix + ENGINE_OPTIMIZER_PREFIX
    entries = {k[len(key):]: state.pop(k) for k in [k for k in state if k.startswith(key)]}
    if not entries:
        return
    if module.optimizer != "engine":
        error_msgs.append(f"{key}*: engine optimizer state in a head built without optimizer='engine'")
        return
    try:
        step = int(entries.pop("step"))
        m = {k[len("exp_avg."):]: t.detach().to("cpu", torch.float32).contiguous().numpy()
             for k, t in entries.items() if k.startswith("exp_avg.")}
        v = {k[len("exp_avg_sq."):]: t.detach().to("cpu", torch.float32).contiguous().numpy()
             for k, t in entries.items() if k.startswith("exp_avg_sq.")}
    except KeyError:
        error_msgs.append(f"{key}step: missing from the engine optimizer state")
        return
    module._pending_optimizer_state = (step, m, v)


def _restore_engine_optimizer_state(module: "TGraphHead", incompatible_keys) -> None:
    """load_state_dict post-hook: the parameters are loaded; upload them, then the optimizer's
    state taken by the pre-hook (its moments go with these values)."""
    pending = getattr(module, "_pending_optimizer_state", None)
    if pending is None:
        return
    module._pending_optimizer_state = None
    module._upload_if_changed()
    module._engine.set_optimizer_state(*pending)
