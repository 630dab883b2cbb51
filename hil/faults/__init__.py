"""Fault injection: the ``[[fault]]`` table (spec), the bus wrapper (bus.FaultyTransport);
plant faults live in plant_emulator/faults.py, process faults in hil/studies/campaign.py."""

from hil.faults.spec import BUS_KINDS, PLANT_KINDS, PROCESS_KINDS, FaultKind, FaultSpec, parse_faults

__all__ = ["BUS_KINDS", "PLANT_KINDS", "PROCESS_KINDS", "FaultKind", "FaultSpec", "parse_faults"]
