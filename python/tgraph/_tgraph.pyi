"""Type stubs of ``tgraph._tgraph``, the package's native half (python/src/lib.rs).

Arrays are numpy arrays; the Python half (``tgraph``, ``tgraph.torch``) converts torch
tensors and checks dtypes before calling these.
"""

from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

class TGraphError(ValueError):
    """Bad input reported by the engine (shapes, values, settings, files, an unknown adapter)."""

class TGraphDeviceError(RuntimeError):
    """A GPU failure reported by the engine (no adapter, a lost device, out of memory, wgpu
    validation, a kernel the device cannot run, non-finite values produced by a step)."""

def build_targets(r: F64, t: F64, offsets: List[int], repr: str = "pair-t",
                  theta_min_deg: float = 1.0) -> Tuple[F32, F32]:
    """``(targets [R, 3], mask [R])`` of world-to-camera poses ``r [N, 3, 3]``, ``t [N, 3]``."""

def metrics_json(pred_r: F64, pred_t: F64, gt_r: F64, gt_t: F64, offsets: List[int],
                 rotation_deg: float = 15.0, center: float = 0.2, translation: float = 0.2) -> str:
    """RelPose++ metrics per sequence length, as JSON."""

def load_rig(path: str) -> Dict[str, Any]:
    """A camera rig (COLMAP, NeRF, TUM or KITTI): ``R``, ``t``, ``names``, ``kind``, ``format``."""

def adapters_json() -> str:
    """Every adapter wgpu sees (name, backend, device_type, driver, driver_info, pci_bus_id,
    limits), as JSON."""

def finish_background_compiles() -> None:
    """Waits for the kernels being compiled in the background (called at exit)."""

class Head:
    """One T-Graph head on the engine."""

    def __init__(self, dim: int, h1: int, h2: int, repr: str, reduction: str, negative_slope: float,
                 adapter: Union[None, str, int] = None, seed: int = 0) -> None: ...
    @property
    def adapter(self) -> str:
        """``name (backend)`` of the adapter the head runs on."""
    @property
    def device_type(self) -> str:
        """``DiscreteGpu``, ``IntegratedGpu``, ``VirtualGpu``, ``Cpu`` or ``Other``."""
    def param_specs(self) -> List[Tuple[str, List[int]]]:
        """Parameter names (official, module order) and shapes."""
    def num_rows(self, offsets: List[int]) -> int:
        """Loss rows of a batch layout."""
    def get_params(self) -> Dict[str, F32]: ...
    def set_params(self, values: Dict[str, F32]) -> None: ...
    def optimizer_state(self) -> Tuple[int, Dict[str, F32], Dict[str, F32]]:
        """``(steps applied, exp_avg, exp_avg_sq)`` of the engine's AdamW."""
    def set_optimizer_state(self, step: int, exp_avg: Dict[str, F32], exp_avg_sq: Dict[str, F32]) -> None: ...
    def gradients(self, features: F32, offsets: List[int], targets: F32,
                  mask: F32) -> Tuple[float, F32, List[F32]]:
        """``(loss, dL/dfeatures [N, D], [dL/dparameter, module order])``, no update."""
    def step(self, features: F32, offsets: List[int], targets: F32, mask: F32,
             want_grad: bool) -> Tuple[float, Optional[F32]]:
        """One engine training step: ``(loss before the update, dL/dfeatures or None)``;
        raises :class:`TGraphDeviceError` (nothing applied) when its gradients are not finite."""
    def predict(self, features: F32, offsets: List[int]) -> F32:
        """Pairwise translations ``[R, 3]``."""
    def set_adamw(self, lr: float, beta1: float, beta2: float, eps: float, weight_decay: float) -> None: ...
    def optimizer_steps(self) -> int: ...
