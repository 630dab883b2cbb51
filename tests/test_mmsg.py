"""hil.mmsg: recvmmsg through ctypes, checked against the standard library's socket.recvmsg on
real UDP sockets over loopback (the same calls as on a SocketCAN socket, which the guest's vcan
tests cover through hil.transport)."""

from __future__ import annotations

import socket
import struct
import time

import pytest

from hil.mmsg import batch_reader

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
CONTROL = socket.CMSG_SPACE(16)


@pytest.fixture
def pair():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield rx, tx
    rx.close()
    tx.close()


def _send(tx: socket.socket, rx: socket.socket, payloads: list[bytes]) -> None:
    for p in payloads:
        tx.sendto(p, rx.getsockname())
    time.sleep(0.05)        # loopback delivery is synchronous; a margin for a loaded machine


def test_reads_every_waiting_datagram_in_order_in_batches(pair) -> None:
    rx, tx = pair
    reader = batch_reader(rx, 2048, CONTROL, count=4)
    assert reader is not None
    assert reader.read() is None                        # empty: None, not an error
    payloads = [bytes([i]) * (i + 1) for i in range(10)] + [b"x" * 2048]
    _send(tx, rx, payloads)
    got: list[bytes] = []
    sizes = []
    while (batch := reader.read()) is not None:
        sizes.append(len(batch))
        got += [d for d, _ in batch]
    assert got == payloads and sizes == [4, 4, 3]
    assert reader.read() is None


def test_ancillary_data_is_what_recvmsg_gives(pair) -> None:
    """Each datagram's SO_TIMESTAMPNS comes back as socket.recvmsg returns it: a list of
    (level, type, data) with the timespec of the kernel's receive time."""
    rx, tx = pair
    reader = batch_reader(rx, 64, CONTROL)
    assert reader is not None
    before = time.time_ns()
    _send(tx, rx, [b"a", b"b"])
    batch = reader.read()
    assert batch is not None and [d for d, _ in batch] == [b"a", b"b"]
    _send(tx, rx, [b"c"])
    data, anc, _flags, _addr = rx.recvmsg(64, CONTROL, socket.MSG_DONTWAIT)
    assert data == b"c"
    for _data, ours in batch:
        assert [(lv, kind, len(v)) for lv, kind, v in ours] == [(lv, kind, len(v)) for lv, kind, v in anc]
        ((level, kind, value),) = ours
        assert (level, kind) == (socket.SOL_SOCKET, SO_TIMESTAMPNS)
        sec, nsec = struct.unpack("@ll", value)
        assert before <= sec * 1_000_000_000 + nsec <= time.time_ns()


def test_a_failure_other_than_empty_raises_oserror(pair) -> None:
    rx, _tx = pair
    reader = batch_reader(rx, 64, CONTROL)
    assert reader is not None
    rx.close()
    with pytest.raises(OSError):
        reader.read()


def test_a_waiting_read_blocks_until_the_first_datagram_or_the_receive_timeout(pair) -> None:
    """read(wait=True): one blocking recvmmsg (MSG_WAITFORONE) that returns with the first
    datagram and whatever else is waiting then, or None when SO_RCVTIMEO passes."""
    import threading

    rx, tx = pair
    reader = batch_reader(rx, 64, CONTROL)
    assert reader is not None
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("@ll", 0, 200_000))
    t0 = time.monotonic()
    assert reader.read(wait=True) is None               # nothing came: the receive timeout
    assert time.monotonic() - t0 >= 0.19
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("@ll", 5, 0))
    timer = threading.Timer(0.3, lambda: [tx.sendto(p, rx.getsockname()) for p in (b"a", b"b")])
    t0 = time.monotonic()
    timer.start()
    try:
        batch = reader.read(wait=True)
    finally:
        timer.join()
    waited = time.monotonic() - t0
    got = [d for d, _ in batch or []]
    while (more := reader.read()) is not None:         # the second may come after the wake-up
        got += [d for d, _ in more]
    assert got == [b"a", b"b"] and 0.25 <= waited < 4.0, (got, waited)
