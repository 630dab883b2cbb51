"""How much command delay does the loop tolerate, per sample period? (why the guest's 2 ms)

The scenario's controller and plant with nothing between them but a delay: each command
takes effect at the plant `delay` after its sample (zero-order hold from then, the RK4
interval split there), for a constant delay that may span several periods. A real-time pair
adds at least its phase (half a period by default) plus the bus and compute time. For each
period the largest delay on a grid (0.25 ms steps by default) under which the case stays
upright for the whole horizon (|x1| < pi/2) is printed, found by bisection between a delay
that holds and one that does not.

    .venv/bin/python bench/bench_delay_margin.py [--scenario part-a] [--case 0]
        [--periods-ms 1,2,3,4,5] [--horizon-s 5] [--step-ms 0.25]
"""

from __future__ import annotations

import argparse
import math
import time

from hil.config import load_scenario, make_controller
from plant_emulator.pendulum import rk4_advance


def upright(scenario_name: str, case: int, period_s: float, delay_s: float, horizon_s: float) -> bool:
    sc = load_scenario(scenario_name, [f"period_s={period_s!r}"])
    ctl = make_controller(sc, None)
    x0 = sc.cases[case].x0
    state, x, p = ctl.initial_state(x0[0]), (x0[0], x0[1]), sc.plant
    pending: list[tuple[float, float]] = []      # (time it takes effect, force)
    u_now, t = 0.0, 0.0
    for k in range(round(horizon_s / period_s)):
        state, u, _ = ctl.step(state, x[0], k * period_s)
        pending.append((k * period_s + delay_s, u))
        end = (k + 1) * period_s
        while pending and pending[0][0] < end:   # commands that take effect in this period
            at, u_next = pending.pop(0)
            if at > t:
                x, t = rk4_advance(t, x, u_now, at - t, p), at
            u_now = u_next
        x, t = rk4_advance(t, x, u_now, end - t, p), end
        if not (math.isfinite(x[0]) and abs(x[0]) < math.pi / 2):
            return False
    return True


def margin_ms(args: argparse.Namespace, period_s: float) -> float | None:
    """The largest grid delay [ms] that holds; None when even no delay fails."""
    ok, bad = 0, 1
    if not upright(args.scenario, args.case, period_s, 0.0, args.horizon_s):
        return None
    while upright(args.scenario, args.case, period_s, bad * args.step_ms * 1e-3, args.horizon_s):
        ok, bad = bad, bad * 2
    while bad - ok > 1:
        mid = (ok + bad) // 2
        if upright(args.scenario, args.case, period_s, mid * args.step_ms * 1e-3, args.horizon_s):
            ok = mid
        else:
            bad = mid
    return ok * args.step_ms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="part-a")
    ap.add_argument("--case", type=int, default=0)
    ap.add_argument("--periods-ms", default="1,2,3,4,5")
    ap.add_argument("--horizon-s", type=float, default=5.0)
    ap.add_argument("--step-ms", type=float, default=0.25)
    args = ap.parse_args()
    print(f"bench_delay_margin: {args.scenario} case {args.case}, {args.horizon_s:g} s, "
          f"delay grid {args.step_ms:g} ms")
    for text in args.periods_ms.split(","):
        period_ms = float(text)
        t0 = time.perf_counter()
        m = margin_ms(args, period_ms * 1e-3)
        where = "fails without delay" if m is None else f"holds a command delay of {m:g} ms"
        print(f"  period {period_ms:g} ms: {where} ({m / period_ms if m is not None else 0:.2f} "
              f"periods; {time.perf_counter() - t0:.1f} s)", flush=True)


if __name__ == "__main__":
    main()
