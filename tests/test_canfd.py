"""CAN FD in the bench's transport: FD frames (up to 64 bytes, the FD flag) and 29-bit ids
through CanTransport, on python-can's virtual bus and on a real SocketCAN vcan0 whose MTU is
the CAN FD MTU (72; the project's guest sets it). The vcan test checks the frames with a plain
SocketCAN raw socket (struct canfd_frame, CAN_RAW_FD_FRAMES), not with the transport."""

from __future__ import annotations

import socket
import struct
from typing import Any

import can
import pytest

from hil.transport import CAN_EFF_FLAG, CANFD_LENGTHS, BusSpec, open_bus

CANFD_FRAME = struct.Struct("=IBB2x64s")    # linux/can.h struct canfd_frame
CAN_RAW_FD_FRAMES = 5                        # linux/can/raw.h
SOL_CAN_RAW = 101


def test_fd_frames_and_extended_ids_cross_the_virtual_bus(virtual_bus: Any) -> None:
    tx = virtual_bus(fd=True, extended=True)
    rx = virtual_bus(fd=True, extended=True)
    payload = bytes(range(64))
    assert tx.send(CAN_EFF_FLAG | 0x8001, payload)
    assert tx.send(0x123, b"\x01\x02")
    f = rx.recv(1.0)
    assert f is not None and f.fd and f.data == payload and f.arbitration_id == CAN_EFF_FLAG | 0x8001
    g = rx.recv(1.0)
    assert g is not None and g.fd and g.data == b"\x01\x02" and g.arbitration_id == 0x123
    tx.close()
    rx.close()


def test_a_classic_transport_still_drops_fd_and_extended_frames(virtual_bus: Any) -> None:
    fd = virtual_bus(fd=True, extended=True)
    classic = virtual_bus()
    fd.send(CAN_EFF_FLAG | 0x8001, bytes(12))
    fd.send(0x10, bytes(4))
    assert classic.recv(0.2) is None
    assert dict(classic.stats.rx_dropped) == {"extended": 1, "fd": 1}
    fd.close()
    classic.close()


def test_frames_the_link_cannot_carry_are_a_clear_error(virtual_bus: Any) -> None:
    classic = virtual_bus()
    fd = virtual_bus(fd=True)
    with pytest.raises(ValueError, match="12 data bytes need a CAN FD transport"):
        classic.send(0x10, bytes(12))
    with pytest.raises(ValueError, match="13 data bytes is not a CAN FD length"):
        fd.send(0x10, bytes(13))
    assert CANFD_LENGTHS[-1] == 64
    classic.close()
    fd.close()


@pytest.mark.vcan
def test_fd_frames_really_cross_vcan_as_fd_frames(vcan0: str) -> None:
    """A 64-byte and a 20-byte frame with a 29-bit id, sent by the transport, arrive at a raw
    FD socket as struct canfd_frame (72 bytes) with their length; and one sent by the raw
    socket arrives at the transport with the FD flag."""
    mtu = int(open(f"/sys/class/net/{vcan0}/mtu").read())
    assert mtu == 72, f"{vcan0} has MTU {mtu}, not the CAN FD MTU"
    raw = socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    raw.setsockopt(SOL_CAN_RAW, CAN_RAW_FD_FRAMES, 1)
    raw.bind((vcan0,))
    raw.settimeout(2.0)
    t = open_bus(BusSpec("socketcan", vcan0), fd=True, extended=True)
    try:
        for n in (64, 20):
            data = bytes((i * 7 + n) & 0xFF for i in range(n))
            assert t.send(CAN_EFF_FLAG | 0x8001, data)
            frame = raw.recv(128)
            assert len(frame) == 72, "not a canfd_frame"
            can_id, length, _flags, body = CANFD_FRAME.unpack(frame)
            assert can_id == CAN_EFF_FLAG | 0x8001 and length == n and body[:n] == data
        body = bytes(range(48))
        raw.send(CANFD_FRAME.pack(CAN_EFF_FLAG | 0x0100, 48, 0x01, body))
        got = t.recv(2.0)
        assert got is not None and got.fd and got.data == body
        assert got.arbitration_id == CAN_EFF_FLAG | 0x0100
        # python-can's own view of the same kind of frame (its socketcan with fd=True)
        with can.Bus(interface="socketcan", channel=vcan0, fd=True) as bus:
            assert t.send(CAN_EFF_FLAG | 0x8001, bytes(32))
            msg = bus.recv(2.0)
            assert msg is not None and msg.is_fd and msg.is_extended_id and msg.dlc == 32
    finally:
        t.close()
        raw.close()
