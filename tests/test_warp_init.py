"""Importing nerfkern on a machine without an NVIDIA driver prints nothing about the driver,
and keeps every other message Warp writes while it starts."""

import os
import subprocess
import sys

import pytest

import nerfkern.kernels as kernels


@pytest.mark.skipif(kernels.cuda_driver_present(), reason="an NVIDIA driver is present: Warp prints no warning")
def test_import_is_quiet_without_a_driver():
    code = "import nerfkern, torch; nerfkern.volume_render(*(torch.ones(1, 2),) * 3, torch.ones(1, 2, 3))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert kernels.NO_DRIVER_LINE not in out.stderr
    # and the line is Warp's own: plain Warp on this machine does print it
    plain = subprocess.run([sys.executable, "-c", "import warp as wp; wp.config.log_level = 30; wp.init()"],
                           capture_output=True, text=True, timeout=300)
    assert kernels.NO_DRIVER_LINE in plain.stderr


def test_filter_drops_only_the_driver_line(capfd):
    def fake_init():
        os.write(2, b"Warp CUDA warning: Could not find or load the NVIDIA CUDA driver. GPU execution ...\n")
        os.write(2, b"Warp warning: something else\n")
        print("python-level", file=sys.stderr)

    kernels.init_without_driver_warning(fake_init)
    err = capfd.readouterr().err
    assert "something else" in err and "python-level" in err
    assert kernels.NO_DRIVER_LINE not in err


def test_filter_keeps_output_and_error_of_a_failing_init(capfd):
    def failing_init():
        os.write(2, b"Warp error: the real reason\n")
        raise RuntimeError("init failed")

    with pytest.raises(RuntimeError, match="init failed"):
        kernels.init_without_driver_warning(failing_init)
    assert "the real reason" in capfd.readouterr().err
