"""A quiet start on a machine without a display: ``import tgraph``, ``tgraph.adapters()`` and a
head's training step print nothing on stderr (Mesa's device-select layer would make libwayland
print ``error: XDG_RUNTIME_DIR is invalid or not set`` there), and the switch that quiets them
stays off whenever a display or the user's own choice is set."""

from __future__ import annotations

import os
import subprocess
import sys
from typing import Dict, Optional

# What a display or the user sets for Mesa's device-select layer (its inputs), and the variable
# libwayland complains about.
DISPLAY_VARS = ("WAYLAND_DISPLAY", "WAYLAND_SOCKET", "DISPLAY", "DRI_PRIME", "MESA_VK_DEVICE_SELECT",
                "NODEVICE_SELECT", "XDG_RUNTIME_DIR")

STEP = r"""
import math, sys
import numpy as np
import tgraph
a = tgraph.adapters()
assert a, "no adapter"
import torch
from tgraph.torch import TGraphHead
offsets = [0, 3, 7]
ang = np.linspace(0, 2 * math.pi, 7, endpoint=False)
c, s, z = np.cos(ang), np.sin(ang), np.zeros(7)
R = np.stack([np.stack([-s, z, c], 1), np.stack([z, z + 1, z], 1), np.stack([-c, z, -s], 1)], 1)
t = np.tile([0.0, 0.0, 3.0], (7, 1))
targets, mask = tgraph.build_targets(R, t, offsets, repr="pair-t")
head = TGraphHead(4, h1=8, h2=8, repr="pair-t")
x = torch.randn(7, 4, requires_grad=True)
opt = torch.optim.SGD(head.parameters(), lr=0.1)
loss = head(x, offsets, targets, mask)
loss.backward()
opt.step()
assert math.isfinite(head(x, offsets, targets, mask).item())
print("ok", len(a))
"""


def headless_run(code: str, cwd, extra: Optional[Dict[str, str]] = None) -> subprocess.CompletedProcess:
    """``python -c code`` with no display variables (a headless machine), outside the source
    tree so that the installed package is imported."""
    env = {k: v for k, v in os.environ.items() if k not in DISPLAY_VARS}
    env.update(extra or {})
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


def test_import_adapters_and_a_step_print_nothing_on_stderr(tmp_path):
    p = headless_run(STEP, tmp_path)
    assert p.returncode == 0, f"failed ({p.returncode}):\n{p.stdout}\n{p.stderr}"
    assert p.stdout.startswith("ok "), p.stdout
    assert p.stderr == "", f"stderr should be empty, got:\n{p.stderr}"


def test_the_switch_is_set_only_without_display_or_user_choice(tmp_path):
    show = "import os, tgraph; print(os.environ.get('NODEVICE_SELECT'))"
    assert headless_run(show, tmp_path).stdout.strip() == "1"
    for var, value in [("DISPLAY", ":0"), ("WAYLAND_DISPLAY", "wayland-0"), ("DRI_PRIME", "1"),
                       ("MESA_VK_DEVICE_SELECT", "1002:67df"), ("NODEVICE_SELECT", "0")]:
        p = headless_run(show, tmp_path, {var: value})
        assert p.returncode == 0, p.stderr
        expected = value if var == "NODEVICE_SELECT" else "None"
        assert p.stdout.strip() == expected, (var, p.stdout, p.stderr)
