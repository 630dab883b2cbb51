"""Benchmarks of the logging path (issue 4's goals).

  1. control-thread cost of the recorder: Recorder.cycle() and Recorder.frame() timed inside a
     1 kHz loop while the writer thread serialises and writes (goal: <= 5 us median added);
     plus the loop's wake-up lateness with and without the recorder
  2. bytes per cycle on disk: a simulation log (cycles only) and a CAN-run-like log (cycles +
     ~3 frames per cycle) (goal: <= 150 B per cycle with compression)
  3. a synthetic 1-hour 1 kHz log (3.6 million cycles) converted to .rrd by `hil review --save`
     in a child process: wall time and peak RSS (goal: <= 60 s, < 1 GiB)

    .venv/bin/python bench/bench_logs.py [--quick] [--keep DIR]

--quick: 6 minutes of synthetic log instead of 60 (for a fast check).
"""

from __future__ import annotations

import argparse
import gc
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from controller.model_file import load_model, model_to_dict  # noqa: E402
from hil.config import load_scenario, make_controller  # noqa: E402
from hil.lockstep import run_case  # noqa: E402
from logs.recorder import Recorder  # noqa: E402
from logs.testing import bench_frames, columns_to_records, smooth_columns  # noqa: E402


def _recorder(path: Path, **kw) -> Recorder:
    sc = load_scenario("part-a")
    return Recorder(path, config_doc=sc.raw, model_doc=model_to_dict(load_model(None)), controller_kind="afwnc",
                    n_theta_f=5, n_theta_g=5, source="bench", **kw)


def _pct(a: np.ndarray) -> str:
    return f"median {np.median(a):.2f} us, p99 {np.percentile(a, 99):.2f} us, max {a.max():.1f} us"


def sink_cost(tmp: Path, seconds: float) -> dict[str, float]:
    """Time rec.cycle / rec.frame in a 1 kHz loop (SCHED_OTHER) with real records from a sim."""
    sc = load_scenario("part-a", [f"duration_s={seconds}"])
    records = []
    run_case(sc, sc.cases[0], make_controller(sc), sink=records.append)
    frames = bench_frames(records)
    per = {}
    for fr in frames:
        per.setdefault((fr[0] - 1_000_000_000_000) // 1_000_000, []).append(fr)
    period = 1_000_000

    def loop(rec: Recorder | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As the real-time runner does it: gc frozen and disabled, a missed slot is skipped."""
        cyc = np.empty(len(records))
        frm: list[float] = []
        late = np.empty(len(records))
        now = time.monotonic_ns
        pc = time.perf_counter_ns
        gc.collect()
        gc.freeze()
        gc.disable()
        t_next = now() + period
        for i, r in enumerate(records):
            d = t_next - now()
            if d > 0:
                time.sleep(d * 1e-9)
            t = now()
            late[i] = (t - t_next) / 1e3
            t_next += period
            if t >= t_next:                      # overrun: skip to the next free slot
                t_next += ((t - t_next) // period + 1) * period
            if rec is None:
                continue
            for fr in per.get(i, ()):
                a = pc()
                rec.frame(*fr)
                frm.append((pc() - a) / 1e3)
            a = pc()
            rec.cycle(r)
            cyc[i] = (pc() - a) / 1e3
        gc.enable()
        gc.unfreeze()
        return cyc, np.array(frm), late

    _, _, late0 = loop(None)
    with _recorder(tmp / "sink.mcap") as rec:
        cyc, frm, late1 = loop(rec)
    st = rec.stats()
    print(f"[1] control-thread cost over {len(records)} cycles at 1 kHz (writer thread running):")
    print(f"    Recorder.cycle(record)  {_pct(cyc)}")
    print(f"    Recorder.frame(...)     {_pct(frm)}  ({len(frm)} frames)")
    print(f"    loop wake-up lateness without recorder: {_pct(late0)}, overruns {int((late0 > 1000).sum())}")
    print(f"    loop wake-up lateness with recorder:    {_pct(late1)}, overruns {int((late1 > 1000).sum())}")
    print(f"    written {st.cycles_written} cycles, {st.frames_written} frames; dropped {st.dropped_cycles} / "
          f"{st.dropped_frames}; queue high water {st.queue_high_water}")
    return {"cycle_median_us": float(np.median(cyc)), "frame_median_us": float(np.median(frm))}


def bytes_per_cycle(tmp: Path) -> dict[str, float]:
    sc = load_scenario("part-a", ["duration_s=20"])
    p = tmp / "sim.mcap"
    with _recorder(p, on_full="block") as rec:
        run_case(sc, sc.cases[0], make_controller(sc), sink=rec.cycle)
    sim = p.stat().st_size / 20000
    sc = load_scenario("part-b", ["duration_s=20"])
    p2 = tmp / "simb.mcap"
    with _recorder(p2, on_full="block") as rec:
        run_case(sc, sc.cases[0], make_controller(sc), sink=rec.cycle)
    simb = p2.stat().st_size / 20000
    cols = smooth_columns(20000)
    recs = list(columns_to_records(cols))
    frames = bench_frames(recs)
    p3 = tmp / "can.mcap"
    with _recorder(p3, on_full="block") as rec:
        fi = 0
        for r in recs:
            while fi < len(frames) and frames[fi][0] < r.timing.scheduled_ns + 1_000_000:
                rec.frame(*frames[fi])
                fi += 1
            rec.cycle(r)
    can = p3.stat().st_size / 20000
    print("[2] bytes per cycle on disk (zstd chunks, all indexes, attachments included):")
    print(f"    simulation, part-a 20 s (cycles only)          {sim:6.1f} B/cycle")
    print(f"    simulation, part-b 20 s (cycles only)          {simb:6.1f} B/cycle")
    print(f"    CAN-run-like, 20 s, timing + {len(frames) / 20000:.1f} frames/cycle   {can:6.1f} B/cycle")
    return {"sim": sim, "simb": simb, "can": can}


def hour_log(path: Path, minutes: float) -> float:
    n = int(minutes * 60_000)
    t0 = time.perf_counter()
    with _recorder(path, on_full="block", queue_size=65536) as rec:
        step = 100_000
        for start in range(0, n, step):
            for r in columns_to_records(smooth_columns(min(step, n - start), start=start)):
                rec.cycle(r)
    dt = time.perf_counter() - t0
    print(f"[3] synthetic {minutes:g}-minute 1 kHz log: {n} cycles, {path.stat().st_size / 1e6:.0f} MB "
          f"({path.stat().st_size / n:.1f} B/cycle), written in {dt:.0f} s")
    return dt


def convert_child(mcap: Path, rrd: Path) -> tuple[float, float]:
    """`hil review --save` in a child; its wall time and peak RSS (ru_maxrss of the children)."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "hil", "review", str(mcap), "--save", str(rrd)],
                       capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"hil review failed:\n{r.stdout}\n{r.stderr}")
    peak_mib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"    {r.stdout.strip()}")
    print(f"    hil review --save: wall {wall:.1f} s (incl. interpreter start), peak RSS {peak_mib:.0f} MiB, "
          f".rrd {rrd.stat().st_size / 1e6:.0f} MB")
    return wall, peak_mib


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="6 minutes of synthetic log instead of 60")
    ap.add_argument("--keep", metavar="DIR", help="keep the files in DIR")
    ap.add_argument("--sink-seconds", type=float, default=10.0)
    args = ap.parse_args()
    tmpd = None
    if args.keep:
        tmp = Path(args.keep)
        tmp.mkdir(parents=True, exist_ok=True)
    else:
        tmpd = tempfile.TemporaryDirectory(prefix="bench-logs-")
        tmp = Path(tmpd.name)
    try:
        s = sink_cost(tmp, args.sink_seconds)
        b = bytes_per_cycle(tmp)
        minutes = 6.0 if args.quick else 60.0
        big = tmp / "hour.mcap"
        hour_log(big, minutes)
        wall, rss = convert_child(big, tmp / "hour.rrd")
        print("\nsummary:")
        print(f"  sink on the control thread: cycle() {s['cycle_median_us']:.2f} us median, frame() "
              f"{s['frame_median_us']:.2f} us median (goal <= 5 us)")
        print(f"  bytes per cycle: sim {b['sim']:.0f} / {b['simb']:.0f} B, CAN-run-like {b['can']:.0f} B (goal <= 150 B)")
        print(f"  {minutes:g}-minute log -> .rrd: {wall:.1f} s, peak RSS {rss:.0f} MiB "
              f"(goal <= 60 s, < 1024 MiB for 60 minutes)")
        ok = (s["cycle_median_us"] <= 5 and s["frame_median_us"] <= 5 and max(b.values()) <= 150
              and wall <= 60 and rss < 1024)
        if not ok:
            print("bench_logs: a goal was MISSED on this machine (see above)")
        return 0 if ok else 1
    finally:
        if tmpd is not None:
            tmpd.cleanup()


if __name__ == "__main__":
    sys.exit(main())
