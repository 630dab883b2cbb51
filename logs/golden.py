"""Regenerate the golden log that guards the controller against unintended change.

    .venv/bin/python -m logs.golden            # writes tests/golden/part-a-00-2s.mcap

It is `hil sim` itself on Part A, first case only (x0 = [pi/6, 0]), 2 s (2000 cycles, about
300 KB):

    hil sim part-a --set duration_s=2 \
        --set 'cases=[{name="x0=[pi/6, 0]", x0=[0.5235987755982988, 0.0]}]' \
        --log tests/golden/part-a-00-2s.mcap

It is written reproducibly (SOURCE_DATE_EPOCH fixed, see logs/recorder.py): regenerating it
with unchanged code gives the same bytes, so git shows no change.
tests/test_replay.py replays it (`hil replay`) and requires every command to be bit-identical.
Regenerate only when a change of the controller's numbers is intended, and say so in the
commit; the test prints the first differing cycle and field otherwise.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

GOLDEN = Path(__file__).resolve().parent.parent / "tests" / "golden" / "part-a-00-2s.mcap"
EPOCH_S = 1767225600          # 2026-01-01T00:00:00Z: the golden log's fixed wall start
ARGS = ["sim", "part-a", "--set", "duration_s=2",
        "--set", 'cases=[{name="x0=[pi/6, 0]", x0=[0.5235987755982988, 0.0]}]']


def main(argv: list[str] | None = None) -> int:
    from hil.cli import main as hil_main

    out = Path(argv[0]) if argv else GOLDEN
    old = os.environ.get("SOURCE_DATE_EPOCH")
    os.environ["SOURCE_DATE_EPOCH"] = str(EPOCH_S)
    try:
        return hil_main([*ARGS, "--log", str(out)])
    finally:
        if old is None:
            del os.environ["SOURCE_DATE_EPOCH"]
        else:
            os.environ["SOURCE_DATE_EPOCH"] = old


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
