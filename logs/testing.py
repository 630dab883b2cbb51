"""Synthetic runs for tests and benchmarks: CycleRecords, CAN frames and events without a plant.

``synthetic_records`` makes records with every field exercised (timing, truth or None,
overruns, status bits, -0.0, tiny and huge values); ``smooth_records`` makes a plausible 1 kHz
run (slowly varying signals, real-time timing) whose compression ratio resembles a real log.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from controller.protocol import Diagnostics
from hil.cycle import NO_TIMING, CycleRecord, CycleTiming


def synthetic_records(n: int, n_f: int = 5, n_g: int = 5, *, seed: int = 0, timing: bool = True,
                      truth_every: int = 3) -> list[CycleRecord]:
    """n records with random values in every field; truth is None on every truth_every-th cycle."""
    rng = np.random.default_rng(seed)
    out = []
    t0 = 1_000_000_000_000
    specials = [0.0, -0.0, 1e-300, -1e300, 5e-324, math.pi]
    for k in range(n):
        v = rng.standard_normal(16 + n_f + n_g) * 10.0 ** rng.integers(-6, 4, 16 + n_f + n_g)
        if k % 7 == 0:
            v[k % len(v)] = specials[k % len(specials)]
        if timing:
            sched = t0 + k * 1_000_000
            tm = CycleTiming(sched, sched + int(rng.integers(0, 200_000)), sched + int(rng.integers(0, 300_000)),
                             sched + int(rng.integers(300_000, 900_000)), int(rng.integers(10_000, 90_000)),
                             bool(rng.random() < 0.05))
        else:
            tm = NO_TIMING
        d = Diagnostics(k * 1e-3, float(v[0]), (float(v[1]), float(v[2]), float(v[3])), (float(v[4]), float(v[5])),
                        float(v[6]), float(v[7]), float(v[8]), float(v[9]), float(v[10]), float(v[11]),
                        int(rng.integers(0, 32)), tuple(float(x) for x in v[16:16 + n_f]),
                        tuple(float(x) for x in v[16 + n_f:]))
        truth = None if truth_every and k % truth_every == 0 else (float(v[12]), float(v[13]))
        out.append(CycleRecord(k, tm, d, truth))
    return out


def smooth_columns(n: int, n_f: int = 5, n_g: int = 5, *, start: int = 0, period_s: float = 1e-3,
                   seed: int = 0) -> dict[str, np.ndarray]:
    """Columns (as read_cycles returns them) of a plausible real-time run, cycles start..start+n."""
    rng = np.random.default_rng(seed + start)
    k = np.arange(start, start + n)
    t = k * period_s
    yd = 0.2 * (np.sin(t) + np.sin(2 * t))
    ydd = 0.2 * (np.cos(t) + 2 * np.cos(2 * t))
    yddd = -0.2 * (np.sin(t) + 4 * np.sin(2 * t))
    x1 = yd + 0.01 * np.sin(7 * t) + 1e-4 * rng.standard_normal(n)
    x2 = ydd + 0.07 * np.cos(7 * t)
    y = np.round(x1 / 1.5339807878856412e-3) * 1.5339807878856412e-3      # 12-bit encoder
    xh1 = x1 + 1e-4 * rng.standard_normal(n)
    xh2 = x2 + 1e-3 * rng.standard_normal(n)
    sched = 1_000_000_000_000 + k * round(period_s * 1e9)
    late = rng.gamma(2.0, 20_000, n).astype(np.int64)
    u = 3 * np.sin(3 * t) + 0.1 * rng.standard_normal(n)
    status = np.where(np.abs(u) > 3.05, 1, 0)
    return {
        "cycle": k.astype(np.int64), "t_s": t, "scheduled_ns": sched, "woke_ns": sched + late,
        "sensor_rx_ns": sched + late + 5_000, "command_tx_ns": sched + late + 60_000,
        "compute_ns": rng.gamma(4.0, 8_000, n).astype(np.int64), "overrun": late > 400_000,
        "y_rad": y, "yd_rad": yd, "yd_dot": ydd, "yd_ddot": yddd, "x_hat1_rad": xh1, "x_hat2_rad_s": xh2,
        "x1_rad": x1, "x2_rad_s": x2, "f_hat": 9.0 * np.sin(x1), "g_hat": 1.2 + 0.01 * np.cos(x1),
        "u_c_n": u, "u_a": 0.01 * rng.standard_normal(n), "u_n": np.clip(u, -3.05, 3.05),
        "s": 1e-3 * rng.standard_normal(n), "status": status.astype(np.int64), "obs_err_rad": y - xh1,
        "theta_f": 1.0 + 1e-3 * np.cumsum(rng.standard_normal((n, n_f)), axis=0) / np.sqrt(n),
        "theta_g": 1.0 + 1e-3 * np.cumsum(rng.standard_normal((n, n_g)), axis=0) / np.sqrt(n),
    }


def columns_to_records(c: dict[str, np.ndarray]) -> Iterator[CycleRecord]:
    """CycleRecords from read_cycles-shaped columns (truth None where x1 is NaN)."""
    cols = {k: v.tolist() for k, v in c.items()}
    tf, tg = cols["theta_f"], cols["theta_g"]
    for i in range(len(cols["cycle"])):
        x1 = cols["x1_rad"][i]
        yield CycleRecord(
            cols["cycle"][i],
            CycleTiming(cols["scheduled_ns"][i], cols["woke_ns"][i], cols["sensor_rx_ns"][i],
                        cols["command_tx_ns"][i], cols["compute_ns"][i], cols["overrun"][i]),
            Diagnostics(cols["t_s"][i], cols["y_rad"][i], (cols["yd_rad"][i], cols["yd_dot"][i], cols["yd_ddot"][i]),
                        (cols["x_hat1_rad"][i], cols["x_hat2_rad_s"][i]), cols["f_hat"][i], cols["g_hat"][i],
                        cols["u_c_n"][i], cols["u_a"][i], cols["u_n"][i], cols["s"][i], cols["status"][i],
                        tuple(tf[i]), tuple(tg[i])),
            None if math.isnan(x1) else (x1, cols["x2_rad_s"][i]))


def bench_frames(records: list[CycleRecord]) -> list[tuple[int, int, bytes, str]]:
    """The frames a CAN run of these records would carry: SENSOR rx, COMMAND tx, TRUTH rx per
    cycle, PLANT_STATUS rx and CONTROLLER_STATUS tx every 10th cycle (encoded with the codec)."""
    from hil.protocol import (Command, Fault, Mode, Node, NodeState, Sensor, Heartbeat, Truth, encode_command,
                              encode_sensor, encode_status, encode_truth)
    out = []
    for r in records:
        k = r.cycle
        base = r.timing.scheduled_ns or 1_000_000_000_000 + k * 1_000_000
        y = max(-200.0, min(200.0, r.diag.y_rad))
        u = max(-2e5, min(2e5, r.diag.u_n))
        out.append((base + 10_000, 0x100, encode_sensor(Sensor(y, k & 0xFFFF, k & 0xF)).data, "rx"))
        if r.truth is not None:
            x1, x2 = (max(-8.0, min(8.0, r.truth[0])), max(-80.0, min(80.0, r.truth[1])))
            out.append((base + 12_000, 0x120, encode_truth(Truth(x1, x2, k & 0xF)).data, "rx"))
        out.append((base + 60_000, 0x101, encode_command(Command(u, Mode.RUN, k & 0xFFFF, k & 0xF)).data, "tx"))
        if k % 10 == 0:
            fault = Fault.SENSOR_TIMEOUT if k >= 900 else Fault.NONE
            st = NodeState.SAFE_STOP if fault else NodeState.RUNNING
            out.append((base + 70_000, 0x111, encode_status(Heartbeat(Node.CONTROLLER, st, fault, 0, (k // 10) & 0xF)).data,
                        "tx"))
            out.append((base + 80_000, 0x110, encode_status(Heartbeat(Node.PLANT, NodeState.RUNNING, Fault.NONE, 0,
                                                                   (k // 10) & 0xF)).data, "rx"))
    return out


def write_log(path: str | Path, records: list[CycleRecord], *, frames: Sequence[tuple[int, int, bytes, str]] = (),
              events: Sequence[dict[str, Any]] = (), n_f: int = 5, n_g: int = 5, **kw: Any) -> Any:
    """A complete log of synthetic records (the AFWNC default model and part-a config embedded)."""
    from controller.model_file import load_model, model_to_dict
    from hil.config import load_scenario
    from logs.recorder import Recorder

    sc = load_scenario("part-a")
    opts: dict[str, Any] = dict(config_doc=sc.raw, model_doc=model_to_dict(load_model(None)), controller_kind="afwnc",
                                n_theta_f=n_f, n_theta_g=n_g, source="test", case_index=0, case_name="synthetic",
                                x0=[0.1, 0.0], on_full="block")
    opts.update(kw)
    fi = 0
    with Recorder(path, **opts) as rec:
        for r in records:
            while fi < len(frames) and frames[fi][0] <= (r.timing.scheduled_ns or 0) + 999_999:
                rec.frame(*frames[fi])
                fi += 1
            rec.cycle(r)
        for f in frames[fi:]:
            rec.frame(*f)
        for e in events:
            rec.event(**e)
    return rec.stats()
