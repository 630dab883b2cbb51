"""hil.progress: the one-line status of bus runs (cycles done, lateness so far), and how a parent
process follows it (hil.bench.run_pair's on_progress)."""

from __future__ import annotations

import io
import subprocess
import sys

import pytest

from hil.cycle import NO_TIMING, CycleRecord, CycleTiming
from hil.progress import PREFIX, CycleProgress


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_lines_count_cycles_and_lateness_at_the_interval():
    clock, out = Clock(), io.StringIO()
    p = CycleProgress(1000, "run", stream=out, interval_s=1.0, clock=clock)
    for k in range(1000):
        clock.t = k * 0.01                               # 10 s of cycles
        late_ns = 1000 * (k % 50)                        # 0 .. 49 µs
        p(CycleRecord(k, CycleTiming(10**9, 10**9 + late_ns, 0, 0, 0, k % 100 == 0), None, None))
    p.close()
    p.close()                                            # idempotent
    lines = out.getvalue().splitlines()
    assert all(ln.startswith(PREFIX) for ln in lines)
    assert 8 <= len(lines) <= 12                          # about one per second, and the last
    assert lines[-1].startswith(f"{PREFIX} run: 1000/1000 cycles (100 %)")
    assert "max 49 µs, overruns 10" in lines[-1] and "mean 24 µs" in lines[-1]
    done = [int(ln.split(": ")[2].split("/")[0]) for ln in lines]
    assert done == sorted(done)


def test_simulation_records_have_no_lateness_and_nothing_is_printed_before_a_cycle():
    out = io.StringIO()
    p = CycleProgress(None, "sim", stream=out, interval_s=0.0)
    p.close()
    assert out.getvalue() == ""
    for k in range(128):
        p(CycleRecord(k, NO_TIMING, None, None))
    p.close()
    assert "lateness" not in out.getvalue() and f"{PREFIX} sim: 128," in out.getvalue()


def test_run_pair_follows_the_controller_progress(tmp_path):
    """_follow_progress hands over the newest complete progress line of a running child's log."""
    from hil.bench import _follow_progress
    import time

    log = tmp_path / "c.log"
    script = (f"import time, sys\nfor i in range(1, 6):\n"
              f"    print('{PREFIX} hil control: ' + str(i) + '/5 cycles', flush=True)\n"
              f"    print('other output', flush=True)\n    time.sleep(0.4)\n")
    with open(log, "wb") as f:
        proc = subprocess.Popen([sys.executable, "-c", script], stdout=f)
        seen: list[str] = []
        _follow_progress(proc, log, time.monotonic() + 60, seen.append)
    assert proc.wait() == 0
    assert seen and all(s.startswith(PREFIX) for s in seen)
    assert [int(s.split(": ")[-1].split("/")[0]) for s in seen] == sorted({int(s.split(": ")[-1].split("/")[0]) for s in seen})


def test_default_model_fit_reports_each_start_and_its_rms():
    """python -m offline_training.default_model (about 80 s) shows a tqdm bar: one step per start."""
    import numpy as np

    from offline_training.default_model import TABLE_2_G, fit, sample
    from plant_emulator.pendulum import PendulumParams

    class Bar:
        def __init__(self) -> None:
            self.n, self.status = 0, []

        def update(self, k: int) -> None:
            self.n += k

        def set_postfix_str(self, s: str) -> None:
            self.status.append(s)

    X, _, g = sample(PendulumParams(), n_per_axis=5)
    bar = Bar()
    fit(X, g, TABLE_2_G[:1], np.random.default_rng(0), starts=2, bar=bar, name="g", max_nfev=3)
    assert bar.n == 2
    assert bar.status and bar.status[0].startswith("g start 1/2: 1 evaluations, rms ")
    assert any(s.startswith("g start 2/2") for s in bar.status)


@pytest.mark.slow
def test_compare_progress_lines_and_quiet(tmp_path):
    def compare(*extra: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "hil", "compare", "--controller", "afwnc", "--scenario",
                               "part-a", "--duration", "0.2", "--jobs", "1", "--out", str(tmp_path), *extra],
                              capture_output=True, text=True, timeout=600)

    loud = compare()
    assert loud.returncode == 0, loud.stderr
    assert "[ 1/4] afwnc" in loud.stderr and "[ 4/4]" in loud.stderr
    quiet = compare("--quiet")
    assert quiet.returncode == 0 and quiet.stderr == ""
    assert quiet.stdout.split("wall time")[0] == loud.stdout.split("wall time")[0]   # the same report


def test_a_blocked_stderr_never_blocks_the_loop():
    """The background writer: a stream that blocks (a paused terminal, a full pipe) holds the
    writer thread only; the loop's calls return, and the final line is written once it drains."""
    import threading

    gate = threading.Event()

    class Blocking(io.StringIO):
        def write(self, s: str) -> int:
            gate.wait()
            return super().write(s)

    clock, out = Clock(), Blocking()
    p = CycleProgress(640, "run", stream=out, interval_s=0.0, clock=clock, background=True)
    done = threading.Event()

    def loop() -> None:
        for k in range(640):
            clock.t = k * 0.01
            p(CycleRecord(k, NO_TIMING, None, None))   # 10 lines posted while the writer waits
        done.set()

    th = threading.Thread(target=loop)
    th.start()
    assert done.wait(30), "the loop blocked on its progress output"
    gate.set()
    p.close()
    th.join()
    lines = out.getvalue().splitlines()
    assert lines and lines[-1].startswith(f"{PREFIX} run: 640/640 cycles (100 %)")
    assert len(lines) < 10       # the newest line wins while the stream is blocked
