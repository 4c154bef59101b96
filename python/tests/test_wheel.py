"""A wheel built with `maturin build` installs into a fresh virtual environment and works."""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import sys

from conftest import REPO


def test_wheel_installs_in_a_fresh_venv(tmp_path):
    # CI hands over the wheel it built (TGRAPH_WHEEL) and runs this suite with no Rust
    # toolchain on PATH, as a user installing the wheel has none; otherwise build one here.
    wheel = os.environ.get("TGRAPH_WHEEL")
    if wheel:
        assert shutil.which("cargo") is None and shutil.which("rustc") is None, \
            "TGRAPH_WHEEL is set: the wheel's suite must run without a Rust toolchain on PATH"
    else:
        maturin = shutil.which("maturin") or os.path.join(os.path.dirname(sys.executable), "maturin")
        assert os.path.exists(maturin), "maturin is not installed next to this Python"
        wheels = tmp_path / "wheels"
        profile = os.environ.get("TGRAPH_WHEEL_PROFILE", "dev")
        subprocess.run([maturin, "build", "--profile", profile, "-q", "-o", str(wheels),
                        "-m", os.path.join(REPO, "python", "Cargo.toml")], check=True)
        (wheel,) = glob.glob(str(wheels / "tgraph-*.whl"))
    assert "abi3" in os.path.basename(wheel), wheel
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = str(venv / "bin" / "python")
    subprocess.run([py, "-m", "pip", "install", "-q", wheel], check=True)
    code = ("import tgraph, numpy as np; "
            "T, M = tgraph.build_targets(np.stack([np.eye(3)] * 2), np.array([[0., 0, 1], [1, 0, 1]]), [0, 2], "
            "repr='relative-t'); assert T.shape == (1, 3) and M.tolist() == [1.0]; "
            "print(tgraph.__file__)")
    p = subprocess.run([py, "-c", code], check=True, capture_output=True, text=True, cwd=str(tmp_path))
    assert str(venv) in p.stdout, p.stdout
