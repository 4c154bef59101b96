"""The runnable scripts of examples/python: the docs' quick start and the DDP equivalence."""

from __future__ import annotations

import os
import re
import subprocess
import sys

from conftest import REPO

EXAMPLES = os.path.join(REPO, "examples", "python")


def run(script: str, *args: str) -> str:
    p = subprocess.run([sys.executable, os.path.join(EXAMPLES, script), *args], capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, f"{script} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}"
    return p.stdout


def test_quickstart_trains_the_backbone_through_the_head():
    out = run("quickstart.py")
    losses = [float(x) for x in re.findall(r"T-Graph loss ([0-9.]+)", out)]
    assert len(losses) == 4, out
    assert losses[-1] < 0.5 * losses[0], out


def test_docs_quickstart_is_the_example():
    """docs/python.md shows exactly examples/python/quickstart.py."""
    with open(os.path.join(REPO, "docs", "python.md"), encoding="utf-8") as f:
        doc = f.read()
    with open(os.path.join(EXAMPLES, "quickstart.py"), encoding="utf-8") as f:
        code = f.read()
    blocks = re.findall(r"```python\n(.*?)```", doc, flags=re.S)
    assert blocks and blocks[0] == code


def test_ddp_gloo_two_ranks_equal_one_process(tmp_path):
    out = run("ddp_gloo.py", "--steps", "3", "--out", str(tmp_path))
    m = re.search(r"max \|rank0 - rank1\| = (\S+), max \|rank0 - single process\| = (\S+),", out)
    assert m, out
    between, to_single = float(m.group(1)), float(m.group(2))
    assert between == 0.0, out
    assert to_single < 1e-5, out
    assert (tmp_path / "rank0.pt").exists() and (tmp_path / "rank1.pt").exists()


def test_pytorch_interop_script_passes_its_selftest():
    """scripts/pytorch_interop.py (check / export against the official module) on faked
    checkpoints: right predictions pass, wrong ones and contradicting --repr fail."""
    script = os.path.join(REPO, "scripts", "pytorch_interop.py")
    p = subprocess.run([sys.executable, script, "selftest"], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, f"selftest failed ({p.returncode}):\n{p.stdout}\n{p.stderr}"
    assert "selftest passed" in p.stdout
