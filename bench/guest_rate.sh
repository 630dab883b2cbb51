#!/usr/bin/env bash
# Which real-time period a emulator + controller pair holds in the UML guest (or on this host's
# vcan0): 5 s of Part A case 0 per period, slots overrun / cycles run.
#   bench/guest_rate.sh [PERIOD_S ...]        default: 0.001 0.002 0.005
# Outside the guest it re-runs itself inside (hil/guest/vcan-guest) unless vcan0 exists here.
# Add load beside it to see the loaded figures: stress-ng --cpu 2 & bench/guest_rate.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
periods=("${@:-0.001 0.002 0.005}")
if [[ ${HIL_GUEST:-} != uml && ! -e /sys/class/net/vcan0 ]]; then
  exec "$PY" -m hil.guest -- bash "$0" ${periods[*]}
fi
tmp=$(mktemp -d)
for p in ${periods[*]}; do
  steps=$("$PY" -c "print(round(5 / $p))")
  "$PY" -m hil emulate part-a --mode realtime --steps 0 --set "period_s=$p" --watchdog-ms 100 \
    --rt-priority 50 --report "$tmp/e.json" >"$tmp/e.log" 2>&1 &
  emu=$!
  "$PY" -m hil control part-a --no-log --mode realtime --steps "$steps" --set "period_s=$p" \
    --sensor-timeout-ms 100 --rt-priority 50 --report "$tmp/c.json" --quiet >"$tmp/c.log" 2>&1 \
    || echo "period $p: controller exit $?"
  kill -TERM "$emu"; wait "$emu" || true
  "$PY" - "$p" "$tmp" <<'EOF'
import json, sys
p, d = sys.argv[1], sys.argv[2]
c, e = (json.load(open(f"{d}/{n}.json")) for n in "ce")
late = c["lateness_us"]
print(f"period {float(p) * 1e3:g} ms: overruns {c['overruns']} of {c['cycles']} cycles "
      f"({100 * c['overruns'] / max(c['cycles'], 1):.1f} %), slots skipped {c['skipped_slots']}, "
      f"lateness p99 {late['p99']:.0f} us max {late['max']:.0f} us, watchdog trips "
      f"{e['watchdog_trips']}; {c['reason']}")
EOF
done
rm -rf "$tmp"
