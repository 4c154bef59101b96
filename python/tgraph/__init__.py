"""tgraph: the T-Graph head of sparse-view camera pose estimation on a wgpu engine.

Geometry runs on the CPU and needs no GPU:

* ``build_targets(R, t, offsets, repr="pair-t", theta_min_deg=1.0) -> (targets, mask)``
* ``metrics(pred_R, pred_t, gt_R, gt_t, offsets) -> dict`` (as ``tgraph metrics --json``)
* ``load_rig(path) -> dict`` (COLMAP, NeRF, TUM or KITTI)

``adapters()`` lists the GPU adapters (as ``tgraph adapters``); ``tgraph.torch.TGraphHead`` is
the head as a ``torch.nn.Module`` (import ``tgraph.torch``; PyTorch is needed for it only).

Poses are world-to-camera (OpenCV axes, ``x_c = R x_w + t``): ``R`` ``[N, 3, 3]``, ``t``
``[N, 3]`` (float64 or float32, numpy arrays or CPU tensors), sequences concatenated with
CSR ``offsets`` ``[B + 1]`` (int64). Errors the engine reports are raised with the engine's
message: bad input as :class:`TGraphError` (a ``ValueError``), a failure of the GPU (no
adapter, a lost device, out of memory, non-finite values produced by a step) as
:class:`TGraphDeviceError` (a ``RuntimeError``).
"""

from __future__ import annotations

import atexit
import json
import os
from typing import Any, Dict, List, Sequence, Tuple

import numpy as np

# A quiet start on a machine without a display, as the CLI's main does it
# (tgraph::gpu::context::quiet_device_select_without_display, same variables, same rule):
# Mesa's Vulkan device-select layer before Mesa 23.1 asks libwayland for a compositor on every
# adapter enumeration, and without one libwayland prints "error: XDG_RUNTIME_DIR is invalid or
# not set in the environment." twice. With no display and no user choice the layer has nothing
# to select by (tgraph ranks adapters itself), so NODEVICE_SELECT=1 turns it off. The Vulkan
# loader reads the variable when an instance is created, at the first adapters() or head, never
# at import. Setting it here is safe: the one hazard of changing the environment is a native
# thread reading it at the same moment, and this runs before the extension is loaded, so
# before tgraph (wgpu, Mesa) has any thread; otherwise it is an os.environ write like any
# other (putenv under the GIL). Nothing is set when any of the inputs is set: then a display
# or the user decides. Child processes inherit it, which only spares them the same messages.
_DEVICE_SELECT_INPUTS = ("WAYLAND_DISPLAY", "WAYLAND_SOCKET", "DISPLAY", "DRI_PRIME",
                         "MESA_VK_DEVICE_SELECT", "NODEVICE_SELECT")
if not any(v in os.environ for v in _DEVICE_SELECT_INPUTS):
    os.environ["NODEVICE_SELECT"] = "1"

from . import _tgraph  # noqa: E402
from ._tgraph import TGraphDeviceError, TGraphError  # noqa: E402

# A kernel still compiling in the background when the interpreter exits can crash it inside
# the driver (lavapipe does, now and then, under load): wait for them at exit.
atexit.register(_tgraph.finish_background_compiles)

__all__ = [
    "TGraphDeviceError",
    "TGraphError",
    "adapters",
    "build_targets",
    "load_rig",
    "metrics",
    "REPRS",
    "REDUCTIONS",
]

#: The two target representations (SPEC §2).
REPRS = ("pair-t", "relative-t")
#: The two loss reductions (SPEC §4).
REDUCTIONS = ("mean", "sum")


def _array(x: Any) -> np.ndarray:
    """A numpy view of an array-like (torch tensors through ``.numpy()``, no import of torch)."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _float64(name: str, x: Any) -> np.ndarray:
    a = _array(x)
    if a.dtype not in (np.float64, np.float32):
        raise TypeError(f"{name} must be float64 or float32, got {a.dtype}")
    return np.ascontiguousarray(a, dtype=np.float64)


def offsets_list(offsets: Any) -> List[int]:
    """CSR offsets as a list of ints (an int64/int32 array or tensor, or a sequence of ints)."""
    if isinstance(offsets, (list, tuple)):
        out = []
        for o in offsets:
            if isinstance(o, bool) or not isinstance(o, (int, np.integer)):
                raise TypeError(f"offsets must be integers, got {type(o).__name__}")
            out.append(int(o))
        return out
    a = _array(offsets)
    if a.dtype.kind not in "iu":
        raise TypeError(f"offsets must be an integer array (int64), got {a.dtype}")
    if a.ndim != 1:
        raise TypeError(f"offsets must be one-dimensional [B + 1], got shape {list(a.shape)}")
    return [int(o) for o in a.tolist()]


def build_targets(R: Any, t: Any, offsets: Any, repr: str = "pair-t",
                  theta_min_deg: float = 1.0) -> Tuple[np.ndarray, np.ndarray]:
    """The normalised T-Graph targets ``[R, 3]`` (float32) and mask ``[R]`` (float32) of a
    batch, rows in the order ``tgraph.torch.TGraphHead`` expects (sequences concatenated,
    pairs ``for j in 1..n: for i in 0..j``; pair-t gives two rows per pair)."""
    return _tgraph.build_targets(_float64("R", R), _float64("t", t), offsets_list(offsets),
                                 repr, float(theta_min_deg))


def metrics(pred_R: Any, pred_t: Any, gt_R: Any, gt_t: Any, offsets: Any, *,
            rotation_deg: float = 15.0, center: float = 0.2,
            translation: float = 0.2) -> Dict[str, Dict[str, float]]:
    """RelPose++ accuracies per number of views: exactly what ``tgraph metrics --json``
    prints, parsed (keys are the view counts as strings, ``"8"``; values hold
    ``rotation_acc``, ``camera_center_acc``, ``translation_acc`` and ``sequences``)."""
    text = _tgraph.metrics_json(_float64("pred_R", pred_R), _float64("pred_t", pred_t),
                                _float64("gt_R", gt_R), _float64("gt_t", gt_t),
                                offsets_list(offsets), float(rotation_deg), float(center),
                                float(translation))
    return json.loads(text)


def load_rig(path: Any) -> Dict[str, Any]:
    """A rig file as ``{"R": [N, 3, 3], "t": [N, 3], "names", "kind", "format"}`` (float64
    world-to-camera poses, one per frame in file order)."""
    return _tgraph.load_rig(str(path))


def adapters() -> List[Dict[str, Any]]:
    """Every GPU adapter wgpu can see, as ``tgraph adapters --json`` lists them (honours
    ``WGPU_BACKEND``). Pick one with ``WGPU_ADAPTER_NAME`` or ``adapter=`` (a name substring or
    an index into this list)."""
    return json.loads(_tgraph.adapters_json())
