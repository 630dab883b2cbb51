"""What the seed paper publishes, in one place: Table 3 and its ordering of the controllers."""

from __future__ import annotations

# Table 3 (Part A, case 1, x0 = [pi/6, 0]): (ISE, IAE); the paper states neither horizon nor
# normalisation, nor a force limit.
PAPER_TABLE_3: dict[str, tuple[float, float]] = {
    "afwnc": (0.0084, 0.0340), "hafc": (0.0149, 0.0497), "afnc": (0.0198, 0.0587)}
PAPER_ORDER = ("afwnc", "hafc", "afnc")          # best first, on both ISE and IAE
LABELS = {"afwnc": "AFWNC (proposed)", "hafc": "HAFC [18]", "afnc": "AFNC [27]"}
