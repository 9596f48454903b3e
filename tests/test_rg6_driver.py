"""The RG6 driver through the real pymodbus client against the Compute Box emulator (loopback)."""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import replace

import pymodbus  # noqa: F401  (a hard requirement of these tests: no skipping into green)
import pytest

from gondola_rt.cell import load_cell
from gondola_rt.drivers.rg6 import REG_CONTROL, REG_STATUS, RG6Error, RG6Fault, RG6Gripper, RG6Status
from peers.rg6_server import RG6Server, free_port

SPEC = load_cell("d435x3").gripper  # RG6: 0..0.16 m, 25..120 N, default 40 N


@pytest.fixture
def server():
    with RG6Server(speed_mm_s=1600.0) as srv:  # a full stroke in 0.1 s
        yield srv


def gripper(srv: RG6Server, **kw) -> RG6Gripper:
    kw.setdefault("busy_timeout_s", 0.6)
    return RG6Gripper(SPEC, host=srv.host, port=srv.port, **kw)


def test_grip_on_an_object_is_one_multi_register_write(server):
    server.emulator.set_object(52.0)
    with gripper(server) as g:
        assert g.close_grip() is True
        assert g.holding() is True
        assert g.width() == pytest.approx(0.052, abs=1e-4)
        st = g.status()
        assert st.grip_detected and not st.busy and st.safety_ok
    # exactly one write for the command: FC16 at 0 with force (1/10 N), width (1/10 mm), grip_w_offset
    assert server.emulator.writes == [(16, 0, [400, 0, 16])]
    assert g.writes == 1


def test_close_without_object_reports_no_grip_and_open_releases(server):
    with gripper(server) as g:
        assert g.close_grip() is False
        assert g.width() == pytest.approx(0.0, abs=1e-4)
        assert g.holding() is False
        server.emulator.set_object(40.0)
        assert g.open() is True  # opening never detects a grip
        assert g.width() == pytest.approx(0.16, abs=1e-4)
        assert g.close_grip() is True and g.holding()
        assert g.open() is True and not g.holding()
    assert [w[1:] for w in server.emulator.writes] == [
        (0, [400, 0, 16]), (0, [400, 1600, 16]), (0, [400, 0, 16]), (0, [400, 1600, 16]),
    ]


def test_width_and_force_are_clamped_to_the_cell_range(server):
    with gripper(server) as g:
        g.move(0.5, force=500.0)  # beyond the RG6: the emulator answers ILLEGAL_VALUE to >1600/>1200
        g.move(-0.2, force=1.0)  # below: width 0, force at the cell's minimum 25 N
        narrow = RG6Gripper(replace(SPEC, width_max=0.1, force_max=60.0), host=server.host, port=server.port,
                            connect=False)
        assert narrow.command_registers(0.15, 100.0) == [600, 1000, 16]
        assert g.command_registers(0.0805, None) == [400, 805, 16]
    assert [w[2] for w in server.emulator.writes] == [[1200, 1600, 16], [250, 0, 16]]


def test_an_unclamped_write_is_refused_by_the_emulator(server):
    with gripper(server) as g, pytest.raises(RG6Error, match="answered"):
        g.write_registers(0, [1300, 800, 16])  # 130 N: what the clamp exists to prevent


def test_busy_is_polled_until_the_fingers_stop():
    with RG6Server(speed_mm_s=400.0) as srv:  # 160 mm in 0.4 s
        with gripper(srv, busy_timeout_s=2.0) as g:
            t0 = time.monotonic()
            res = g.move(0.0)
            took = time.monotonic() - t0
            assert 0.35 <= took < 1.5, took
            assert res.ok and not res.status.busy and res.width == pytest.approx(0.0, abs=1e-4)
            assert srv.emulator.reads >= 5  # it polled, it did not sleep blindly
            # a command while a previous move is still running is held back until busy clears
            g.write_registers(0, [400, 1600, 16])  # start opening behind the driver's back
            assert g.status().busy
            res = g.move(0.08)
            assert res.width == pytest.approx(0.08, abs=2e-4)
        # the emulator accepted both (none were ignored as "sent while busy")
        assert srv.emulator.s.ignored == 0


def test_a_gripper_that_stays_busy_raises_with_a_clear_message_and_sends_stop(server):
    server.emulator.jam_next_command()
    with gripper(server, busy_timeout_s=0.4) as g:
        t0 = time.monotonic()
        with pytest.raises(RG6Fault, match=r"still busy .*sent stop") as ei:
            g.close_grip()
        assert time.monotonic() - t0 < 2.0
        assert "127.0.0.1" in str(ei.value) and "unit 65" in str(ei.value)
        assert g.last_error == str(ei.value)
        assert server.emulator.writes[-1][1:] == (REG_CONTROL, [8])  # the stop
        # already busy before the command: it waits, then gives up (bounded), never hangs
        t0 = time.monotonic()
        with pytest.raises(RG6Fault, match="before the command"):
            g.open()
        assert time.monotonic() - t0 < 2.0


def test_stays_busy_can_return_false_instead_of_raising(server):
    server.emulator.stay_busy()
    with gripper(server, busy_timeout_s=0.3, raise_on_fault=False) as g:
        assert g.open() is False
        assert g.close_grip() is False
        assert "still busy" in g.last_error


def test_safety_error_is_reported(server):
    server.emulator.inject_safety_error()
    with gripper(server) as g:
        st = g.status()
        assert st.safety_error and not st.safety_ok and "safety_error" in st.describe()
        with pytest.raises(RG6Fault, match="safety error"):
            g.close_grip()
    assert not any(w[1] == 0 for w in server.emulator.writes)  # no command went out


def test_status_bits_decode():
    st = RG6Status.from_register(0b1010110)
    assert (st.busy, st.grip_detected, st.s1_pushed, st.s1_triggered, st.s2_pushed, st.s2_triggered,
            st.safety_error) == (False, True, True, False, True, False, True)
    assert RG6Status.from_register(0b1000).safety_ok is False  # S1 triggered
    assert RG6Status.from_register(0b11).describe() == "status 0x0003 (busy, grip_detected)"


def test_fingertip_offset_is_in_the_width_read_back():
    with RG6Server(speed_mm_s=1600.0, fingertip_offset_mm=5.0, width_mm=100.0) as srv, gripper(srv) as g:
        assert g.raw_width() == pytest.approx(0.100)
        assert g.width() == pytest.approx(0.090)  # 100 mm - 2 x 5 mm
        assert g.fingertip_offset() == pytest.approx(0.005)
        g.move(0.06)  # targets the width with offset
        assert g.width() == pytest.approx(0.06, abs=1e-4)
        assert g.raw_width() == pytest.approx(0.07, abs=1e-4)


def test_unreachable_compute_box_fails_fast_with_the_fix():
    port = free_port()  # nothing listens there
    t0 = time.monotonic()
    with pytest.raises(RG6Error, match=r"cannot connect to the RG6 Compute Box 127\.0\.0\.1:\d+ \(unit 65\).*gripper\.host"):
        RG6Gripper(SPEC, host="127.0.0.1", port=port, timeout_s=0.5)
    assert time.monotonic() - t0 < 3.0


def test_wrong_unit_is_an_error_not_a_hang(server):
    with gripper(server, unit=1, timeout_s=0.5) as g:
        t0 = time.monotonic()
        with pytest.raises(RG6Error, match="register 268"):
            g.status()
        assert time.monotonic() - t0 < 3.0


def test_a_silent_peer_times_out():
    """A TCP listener that accepts and never answers: each request is bounded by timeout_s."""
    lst = socket.socket()
    lst.bind(("127.0.0.1", 0))
    lst.listen(1)
    port = lst.getsockname()[1]
    conns = []
    t = threading.Thread(target=lambda: conns.append(lst.accept()), daemon=True)
    t.start()
    try:
        g = RG6Gripper(SPEC, host="127.0.0.1", port=port, timeout_s=0.3)
        t0 = time.monotonic()
        with pytest.raises(RG6Error, match=f"register {REG_STATUS}"):
            g.holding()
        assert time.monotonic() - t0 < 3.0
        g.close()
    finally:
        for c, _ in conns:
            c.close()
        lst.close()
