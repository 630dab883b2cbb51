"""Every datagram waiting in a socket, in one system call: recvmmsg(2) through ctypes.

A loop that drains a socket with recvmsg makes one system call per frame and one more that finds
the socket empty; in the User-Mode-Linux guest each costs 20-40 us, and a CiA 402 cycle drains
three or four frames on each side. ``BatchReader.read()`` takes up to ``count`` datagrams in one
non-blocking recvmmsg, each with its ancillary data (the SO_TIMESTAMPNS stamp) in the form
``socket.recvmsg`` gives it. Linux only; ``batch_reader()`` says None where libc has no
recvmmsg, and the caller reads one datagram at a time.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import socket
import struct
import sys
from typing import Any

Ancillary = list[tuple[int, int, bytes]]


class _Iovec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class _Msghdr(ctypes.Structure):
    _fields_ = [("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32),
                ("msg_iov", ctypes.POINTER(_Iovec)), ("msg_iovlen", ctypes.c_size_t),
                ("msg_control", ctypes.c_void_p), ("msg_controllen", ctypes.c_size_t),
                ("msg_flags", ctypes.c_int)]


class _Mmsghdr(ctypes.Structure):
    _fields_ = [("msg_hdr", _Msghdr), ("msg_len", ctypes.c_uint)]


MSG_WAITFORONE = getattr(socket, "MSG_WAITFORONE", 0x10000)
_CMSG_HDR = struct.Struct("@Nii")          # cmsg_len (size_t), cmsg_level, cmsg_type
_ALIGN = ctypes.sizeof(ctypes.c_size_t)


def _align(n: int) -> int:
    return (n + _ALIGN - 1) & ~(_ALIGN - 1)


_CMSG_DATA = _align(_CMSG_HDR.size)


def _recvmmsg() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.recvmmsg
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.POINTER(_Mmsghdr), ctypes.c_uint, ctypes.c_int,
                   ctypes.c_void_p]
    fn.restype = ctypes.c_int
    return fn


_RECVMMSG = _recvmmsg()


class BatchReader:
    """Non-blocking recvmmsg on one socket into ``count`` preallocated buffers of ``size`` bytes
    (and ``control`` bytes of ancillary data each)."""

    def __init__(self, sock: socket.socket, size: int, control: int, count: int = 16) -> None:
        assert _RECVMMSG is not None
        self.count = count
        self._fd = sock.fileno()
        self._size, self._control = size, control
        self._bufs = [ctypes.create_string_buffer(size) for _ in range(count)]
        self._addrs = [ctypes.addressof(b) for b in self._bufs]
        self._ctrls = [ctypes.create_string_buffer(control) for _ in range(count)]
        self._iov = (_Iovec * count)()
        self._msgs = (_Mmsghdr * count)()
        for i in range(count):
            self._iov[i].iov_base = self._addrs[i]
            self._iov[i].iov_len = size
            hdr = self._msgs[i].msg_hdr
            hdr.msg_iov = ctypes.pointer(self._iov[i])
            hdr.msg_iovlen = 1
            hdr.msg_control = ctypes.addressof(self._ctrls[i])
            hdr.msg_controllen = control
        self._used = 0          # headers the last call filled in (the kernel rewrote their lengths)

    def read(self, wait: bool = False) -> list[tuple[bytes, Ancillary]] | None:
        """The datagrams waiting now (at most ``count``), in arrival order; None when there are
        none. ``wait``: block until the first arrives (MSG_WAITFORONE; a blocking socket), bounded
        by the socket's SO_RCVTIMEO; None when that passes or a signal comes. Raises OSError for
        any other failure (as socket.recvmsg would)."""
        msgs = self._msgs
        for i in range(self._used):
            hdr = msgs[i].msg_hdr
            hdr.msg_controllen = self._control
            hdr.msg_flags = 0
        n = _RECVMMSG(self._fd, msgs, self.count, MSG_WAITFORONE if wait else socket.MSG_DONTWAIT, None)
        if n < 0:
            self._used = 0
            err = ctypes.get_errno()
            if err in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
                return None
            raise OSError(err, os.strerror(err))
        self._used = n
        string_at, addrs, ctrls, ancillary = ctypes.string_at, self._addrs, self._ctrls, self._ancillary
        out = []
        for i in range(n):
            m = msgs[i]
            out.append((string_at(addrs[i], m.msg_len), ancillary(ctrls[i], m.msg_hdr.msg_controllen)))
        return out or None

    @staticmethod
    def _ancillary(buf: Any, length: int) -> Ancillary:
        anc: Ancillary = []
        off = 0
        while off + _CMSG_HDR.size <= length:
            clen, level, kind = _CMSG_HDR.unpack_from(buf, off)
            if clen < _CMSG_HDR.size:
                break
            anc.append((level, kind, buf.raw[off + _CMSG_DATA:off + clen]))
            off += _align(clen)
        return anc


def batch_reader(sock: socket.socket, size: int, control: int, count: int = 16) -> BatchReader | None:
    """A BatchReader for ``sock``, or None where libc has no recvmmsg."""
    return None if _RECVMMSG is None else BatchReader(sock, size, control, count)
