"""hil: a hardware-in-the-loop bench for adaptive control over CAN."""

import os

# One BLAS thread per process, set before numpy loads (inherited by every child: emulator,
# pool workers, the guest's pytest). The control laws use small matrices that gain nothing
# from BLAS threads, while OpenBLAS's idle threads spin on the other core after each call:
# measured, a lockstep run alone took 1.4x the wall time and both cores, a 2-worker pool ran
# at 1.03x one process, and the real-time loops' partner process lost that core. Set
# OPENBLAS_NUM_THREADS (or OMP_NUM_THREADS) yourself to override.
if "OMP_NUM_THREADS" not in os.environ:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

__version__ = "0.1.0"
