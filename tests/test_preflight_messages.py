"""What preflight and the RealSense driver say when pyrealsense2 cannot be imported, and that the
gripper probe prints nothing of pymodbus's own."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from gondola_rt.cell import load_cell
from gondola_rt.drivers.realsense import RealSenseImportError, import_rs
from gondola_rt.drivers.preflight import preflight

CELL = load_cell("d435x3")
ROOT = Path(__file__).resolve().parents[1]
LIBUSB_MISSING = "libusb-1.0.so.0: cannot open shared object file: No such file or directory"


class _FailingImport:
    """A meta path finder that makes `import pyrealsense2` raise `error`, as the loader would."""

    def __init__(self, error: BaseException) -> None:
        self.error = error

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "pyrealsense2":
            raise self.error
        return None


@pytest.fixture
def rs_import_raises(monkeypatch):
    def install(error: BaseException) -> None:
        for name in [m for m in sys.modules if m.split(".")[0] == "pyrealsense2"]:
            monkeypatch.delitem(sys.modules, name)
        monkeypatch.setattr(sys, "meta_path", [_FailingImport(error), *sys.meta_path])

    return install


def _camera_check() -> tuple[str, str]:
    (r,) = preflight(CELL, robot=False, gripper=False)
    assert r.name == "cameras" and not r.ok
    return r.message, r.fix


@pytest.mark.parametrize("error", [ImportError(LIBUSB_MISSING), OSError(LIBUSB_MISSING)])
def test_a_missing_libusb_is_named_with_the_package_to_install(rs_import_raises, error):
    rs_import_raises(error)
    message, fix = _camera_check()
    assert message.startswith("pyrealsense2 is installed but cannot load libusb-1.0.so.0")
    assert "not installed" not in message
    assert fix == "install it with `sudo apt-get install libusb-1.0-0`"
    # the driver says the same, from the same place
    with pytest.raises(RealSenseImportError) as e:
        import_rs()
    assert e.value.what == message and e.value.fix == fix


def test_another_missing_library_is_named(rs_import_raises):
    rs_import_raises(ImportError("librealsense2.so.2.55: cannot open shared object file: No such file or directory"))
    message, fix = _camera_check()
    assert "cannot load librealsense2.so.2.55" in message and "librealsense2.so.2.55" in fix


def test_not_installed_is_still_not_installed(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import raises ModuleNotFoundError
    message, fix = _camera_check()
    assert message == "pyrealsense2 is not installed" and "pip install pyrealsense2" in fix


def test_a_broken_install_says_reinstall(rs_import_raises):
    rs_import_raises(ImportError("pyrealsense2.so: undefined symbol: _ZN7rs2_foo"))
    message, fix = _camera_check()
    assert "installed but does not import" in message and "undefined symbol" in message
    assert "--force-reinstall" in fix


def test_the_gripper_probe_prints_no_pymodbus_log_line():
    # nothing listens on the port: pymodbus logs "Connection to (...) failed" through its own logger,
    # which without a handler would reach stderr through logging's last-resort handler
    code = ("from peers.rg6_server import free_port\n"
            "from gondola_rt.cell import load_cell\n"
            "from gondola_rt.drivers.preflight import preflight\n"
            "(r,) = preflight(load_cell('d435x3'), gripper_host='127.0.0.1', gripper_port=free_port(), "
            "robot=False, cameras=False, timeout_s=0.5)\n"
            "print(r.ok, r.message)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True,
                         cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT / "tests")})
    assert out.stdout.startswith("False cannot connect to the RG6 Compute Box 127.0.0.1")
    assert out.stderr == ""
