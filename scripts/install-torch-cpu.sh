#!/usr/bin/env bash
# install-torch-cpu.sh: a virtual environment with a CPU-usable PyTorch 2.15.0, numpy and
# safetensors, for the Python package's tests and the PyTorch-side scripts.
#
# Usage: scripts/install-torch-cpu.sh [VENV_DIR]   (default: $TMPDIR/tgraph-torch-venv)
#
# Why it looks like this: a plain `pip install torch` on Linux x86_64 pulls the CUDA build with
# several GB of CUDA wheels (triton, the CUDA toolkit, ...). Its shared libraries link the CUDA
# runtime libraries, so `pip install --no-deps torch` alone cannot even `import torch`: we add
# exactly those NVIDIA library wheels, without their own dependencies, and skip triton,
# cuda-toolkit, cuda-bindings, cuda-pathfinder, cuda-cccl and nvtx, which CPU use never loads.
# Re-running it on an existing environment only checks it.
set -euo pipefail
VENV="${1:-${TMPDIR:-/tmp}/tgraph-torch-venv}"
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
PY="$VENV/bin/python"
if ! "$PY" -c "import torch, numpy, safetensors" 2>/dev/null; then
  "$PY" -m pip install -q --upgrade pip
  "$PY" -m pip install -q --no-deps torch==2.15.0 \
    nvidia-cublas==13.4.1.3 nvidia-cudnn-cu13==9.26.0.51 nvidia-cuda-nvrtc==13.2.86 \
    nvidia-cuda-runtime==13.2.86 nvidia-cuda-cupti==13.2.86 nvidia-cufft==12.2.0.57 \
    nvidia-nvjitlink==13.5.79 nvidia-cusparse==12.7.10.12 nvidia-cusparselt-cu13==0.8.1 \
    nvidia-cusolver==12.2.0.11 nvidia-nccl-cu13==2.30.7 nvidia-nvshmem-cu13==3.7.2 \
    nvidia-cufile==1.17.1.22
  "$PY" -m pip install -q filelock typing-extensions sympy networkx jinja2 fsspec mpmath \
    markupsafe safetensors numpy
fi
"$PY" -c "import torch, safetensors, numpy; print('torch', torch.__version__, 'cuda', \
torch.cuda.is_available(), (torch.randn(2, 2) @ torch.randn(2, 2)).shape)"
