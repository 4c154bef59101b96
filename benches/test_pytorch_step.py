"""CPU tests of benches/pytorch_step.py's device code: the code path `--device cuda` runs
(device checks, precisions, the TF32 switches, autocast, event timing, the server protocol),
run on the CPU with the host-clock events. `python -m pytest benches/test_pytorch_step.py`.
"""

import io
import os
import subprocess
import sys
import time

import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import pytorch_step as ps  # noqa: E402

SCRIPT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "pytorch_step.py")


@pytest.fixture
def every_precision_on_cpu(monkeypatch):
    """The CUDA rows' precisions, on the CPU (TF32 switches and bf16 autocast exist there)."""
    monkeypatch.setattr(ps, "precisions", lambda device: ps.PRECISIONS)


def test_cuda_without_cuda_is_one_error_line(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ps.DeviceError) as e:
        ps.check_device("cuda")
    assert "torch.cuda.is_available() is False" in str(e.value) and "\n" not in str(e.value)
    out = io.StringIO()
    assert ps.serve("fused", "cuda", out=out, inp=io.StringIO("peak\n")) == 2
    lines = out.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --device cuda:"), lines


def test_check_device_exits_2_with_one_line():
    # No visible GPU, even on a machine with one.
    env = dict(os.environ, CUDA_VISIBLE_DEVICES="")
    r = subprocess.run([sys.executable, SCRIPT, "--check-device", "--device", "cuda"],
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 2, r
    assert r.stdout.count("\n") == 1 and r.stdout.startswith("error: --device cuda:"), r.stdout
    r = subprocess.run([sys.executable, SCRIPT, "--check-device", "--device", "cpu"],
                       capture_output=True, text=True, timeout=600)
    assert (r.returncode, r.stdout) == (0, "ok cpu\n"), r


def test_precisions_and_adamw_per_device():
    assert ps.precisions("cuda") == ("fp32", "tf32", "bf16")
    assert ps.precisions("cpu") == ("fp32",) and ps.precisions("mps") == ("fp32",)
    assert ps.default_adamw("cpu") == "default"
    assert ps.default_adamw("cuda") == "fused" and ps.default_adamw("mps") == "fused"
    assert ps.sgemm_size("cpu") == 2048 and ps.sgemm_size("cuda") == 4096
    with pytest.raises(ps.DeviceError):
        ps.make_step("pair-t", 1, 3, True, "default", "cpu", "tf32")


def tf32_during_backward(precision):
    """allow_tf32 as seen by the backward of one step in ``precision`` (and after it)."""
    step, _ = ps.make_step("pair-t", 1, 3, True, "default", "cpu", precision)
    seen = []
    orig = torch.Tensor.backward

    def spy(self, *a, **k):
        seen.append((torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32))
        return orig(self, *a, **k)

    torch.Tensor.backward = spy
    try:
        step().item()
    finally:
        torch.Tensor.backward = orig
    return seen, torch.backends.cuda.matmul.allow_tf32


def test_tf32_is_off_for_fp32_and_on_for_tf32_in_the_backward_too(every_precision_on_cpu):
    ps.set_tf32(False)
    assert tf32_during_backward("fp32") == ([(False, False)], False)
    assert tf32_during_backward("tf32") == ([(True, True)], False)
    assert tf32_during_backward("bf16") == ([(False, False)], False)


def test_bf16_autocast_runs_the_forward_in_bf16_and_keeps_fp32_weights(every_precision_on_cpu):
    losses = {}
    for precision in ("fp32", "bf16"):
        step, _ = ps.make_step("pair-t", 2, 3, True, "default", "cpu", precision)
        losses[precision] = step().item()
    assert losses["fp32"] != losses["bf16"], "autocast changed nothing"
    assert abs(losses["bf16"] - losses["fp32"]) < 0.05 * abs(losses["fp32"]), losses
    with ps.autocast("cpu", "bf16"):
        assert torch.mm(torch.ones(2, 2), torch.ones(2, 2)).dtype == torch.bfloat16
    with ps.autocast("cpu", "fp32"):
        assert torch.mm(torch.ones(2, 2), torch.ones(2, 2)).dtype == torch.float32


def test_device_time_measures_wall_and_events():
    dev = ps.Device("cpu")
    assert not dev.has_events
    wall, event = dev.time(lambda: torch.mm(torch.ones(256, 256), torch.ones(256, 256)))
    assert 0 < event <= wall, (wall, event)
    # A one-element result (a step's loss) is read on the host after the end event.
    read = []

    class Loss:
        def numel(self):
            return 1

        def item(self):
            read.append(time.perf_counter())
            return 0.0

    monkey = torch.is_tensor
    try:
        torch.is_tensor = lambda x: isinstance(x, Loss) or monkey(x)
        dev.time(lambda: Loss())
    finally:
        torch.is_tensor = monkey
    assert len(read) == 1


def test_serve_answers_wall_and_event_per_request(every_precision_on_cpu, monkeypatch):
    # A small yardstick: the protocol is under test here, not the machine.
    small = ps.Yardstick.__init__

    def init(self, dev, size=None, copy_bytes=None):
        small(self, dev, 128, 1 << 20)

    monkeypatch.setattr(ps.Yardstick, "__init__", init)
    requests = "peak\npeak tf32\ncopy\nstep pair-t 1 3 factorised\nstep relative-t 1 3 naive bf16\n"
    out = io.StringIO()
    assert ps.serve("default", "cpu", out=out, inp=io.StringIO(requests)) == 0
    lines = out.getvalue().splitlines()
    assert lines[0] == "ready fp32 tf32 bf16", lines
    assert len(lines) == 6, lines
    for line in lines[1:]:
        wall, event = (float(w) for w in line.split())
        assert wall > 0 and event > 0, line
    out = io.StringIO()
    assert ps.serve("default", "cpu", out=out, inp=io.StringIO("step pair-t 1 3 sideways\n")) == 1
    assert out.getvalue().splitlines()[-1].startswith("error: unknown request"), out.getvalue()


def test_standalone_quick_run_on_cpu(tmp_path):
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, SCRIPT, "--device", "cpu", "--quick", "--warmup", "1", "--iters", "1",
                        "--json", str(out)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    import json
    report = json.loads(out.read_text())
    assert report["device"] == "cpu" and report["sgemm_size"] == 2048
    assert [s["precision"] for s in report["steps"]] == ["fp32", "fp32"]
