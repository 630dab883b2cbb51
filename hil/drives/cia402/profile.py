"""CiA 301 / 402 / 406 constants and the CiA 402 power state machine, as pure functions.

The state machine follows the transition table of CiA 402 (IEC 61800-7-201, figure "state
machine of the power drive system"); ``transition`` returns the new state and the number of
the transition taken, so a test can walk every row of the table:

     0  start                 -> not ready to switch on   (automatic)
     1  not ready             -> switch on disabled       (automatic, self-test done)
     2  switch on disabled    -> ready to switch on       Shutdown
     3  ready to switch on    -> switched on              Switch on
     4  switched on           -> operation enabled        Enable operation
     5  operation enabled     -> switched on              Disable operation
     6  switched on           -> ready to switch on       Shutdown
     7  ready to switch on    -> switch on disabled       Quick stop / Disable voltage
     8  operation enabled     -> ready to switch on       Shutdown
     9  operation enabled     -> switch on disabled       Disable voltage
    10  switched on           -> switch on disabled       Quick stop / Disable voltage
    11  operation enabled     -> quick stop active        Quick stop
    12  quick stop active     -> switch on disabled       Disable voltage, or the quick stop ramp done
    13  any (fault)           -> fault reaction active    a fault occurs
    14  fault reaction active -> fault                    the fault reaction (ramp) done
    15  fault                 -> switch on disabled       Fault reset (rising edge of bit 7)
    16  quick stop active     -> operation enabled        Enable operation (only for quick stop
                                                          option codes 5..8; this drive uses 2)
"""

from __future__ import annotations

from enum import IntEnum
from importlib import resources
from pathlib import Path
from typing import Final

# ------------------------------------------------------------------ CiA 301 COB-IDs (11 bit)
NMT_ID: Final = 0x000
SYNC_ID: Final = 0x080
EMCY_BASE: Final = 0x080
TPDO_BASE: Final = (0x180, 0x280, 0x380, 0x480)
RPDO_BASE: Final = (0x200, 0x300, 0x400, 0x500)
SDO_TX_BASE: Final = 0x580      # server -> client
SDO_RX_BASE: Final = 0x600      # client -> server
HEARTBEAT_BASE: Final = 0x700

# NMT states as carried in heartbeat / boot-up frames
NMT_STATES: Final = {0x00: "INITIALISING", 0x04: "STOPPED", 0x05: "OPERATIONAL",
                     0x7F: "PRE-OPERATIONAL"}

# ------------------------------------------------------------------ object indices
DEVICE_TYPE: Final = 0x1000
ERROR_REGISTER: Final = 0x1001
SYNC_OVERFLOW: Final = 0x1019
CONSUMER_HEARTBEAT: Final = 0x1016
PRODUCER_HEARTBEAT: Final = 0x1017
IDENTITY: Final = 0x1018
TORQUE_CONSTANT: Final = 0x2000         # manufacturer: uN m / A
INJECT_FAULT: Final = 0x2001            # manufacturer: emulator test hook
SAMPLE_COUNTER: Final = 0x2002          # manufacturer: the SYNC counter of the sample (emulator)
ABORT_CONNECTION_OPTION: Final = 0x6007
ERROR_CODE: Final = 0x603F
CONTROLWORD: Final = 0x6040
STATUSWORD: Final = 0x6041
QUICK_STOP_OPTION: Final = 0x605A
FAULT_REACTION_OPTION: Final = 0x605E
MODES_OF_OPERATION: Final = 0x6060
MODES_DISPLAY: Final = 0x6061
POSITION_ACTUAL: Final = 0x6064
VELOCITY_ACTUAL: Final = 0x606C
TARGET_TORQUE: Final = 0x6071
MAX_TORQUE: Final = 0x6072
RATED_CURRENT: Final = 0x6075
RATED_TORQUE: Final = 0x6076
TORQUE_ACTUAL: Final = 0x6077
CURRENT_ACTUAL: Final = 0x6078
TORQUE_SLOPE: Final = 0x6087
ENCODER_RESOLUTION: Final = 0x608F
SUPPORTED_MODES: Final = 0x6502
# CiA 406
ENC_UNITS_PER_REV: Final = 0x6001
ENC_TOTAL_RANGE: Final = 0x6002
ENC_PRESET: Final = 0x6003
ENC_POSITION: Final = 0x6004

PROFILE_DRIVE: Final = 402
PROFILE_ENCODER: Final = 406
MODE_CST: Final = 10                    # cyclic synchronous torque
MODE_PROFILE_TORQUE: Final = 4
SUPPORTS_CST: Final = 1 << 9            # 0x6502 bit 9

# EMCY / 0x603F error codes used by the emulated drive (CiA 301 / 402)
ERR_NONE: Final = 0x0000
ERR_HEARTBEAT: Final = 0x8130           # life guard error or heartbeat error
ERR_OVERCURRENT: Final = 0x2310         # continuous over-current
ERR_GENERIC: Final = 0x1000
ERROR_REGISTER_GENERIC: Final = 0x01
ERROR_REGISTER_CURRENT: Final = 0x02
ERROR_REGISTER_COMMUNICATION: Final = 0x10


def error_register_bits(code: int) -> int:
    """The 0x1001 error register for an error code (CiA 301: bit 0 generic + its class)."""
    klass = code >> 12
    extra = {0x2: ERROR_REGISTER_CURRENT, 0x8: ERROR_REGISTER_COMMUNICATION}.get(klass, 0)
    return ERROR_REGISTER_GENERIC | extra if code else 0


def eds_path(name: str) -> Path:
    """The shipped EDS file ``name`` ("servo_drive" or "encoder")."""
    p = resources.files("hil.drives.cia402").joinpath(f"{name}.eds")
    return Path(str(p))


DRIVE_EDS: Final = eds_path("servo_drive")
ENCODER_EDS: Final = eds_path("encoder")


# ------------------------------------------------------------------ the power state machine
class DriveState(IntEnum):
    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


# statusword bits 0..6 per state (bit 4 "voltage enabled" and bit 9 "remote" are added by
# ``statusword``); (mask, value) as the standard decodes them
_STATUS_BITS: Final = {
    DriveState.NOT_READY_TO_SWITCH_ON: 0x00,
    DriveState.SWITCH_ON_DISABLED: 0x40,
    DriveState.READY_TO_SWITCH_ON: 0x21,
    DriveState.SWITCHED_ON: 0x23,
    DriveState.OPERATION_ENABLED: 0x27,
    DriveState.QUICK_STOP_ACTIVE: 0x07,
    DriveState.FAULT_REACTION_ACTIVE: 0x0F,
    DriveState.FAULT: 0x08,
}
_DECODE: Final = (  # checked in this order
    (0x4F, 0x00, DriveState.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, DriveState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, DriveState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, DriveState.SWITCHED_ON),
    (0x6F, 0x27, DriveState.OPERATION_ENABLED),
    (0x6F, 0x07, DriveState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, DriveState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, DriveState.FAULT),
)
SW_FAULT: Final = 1 << 3
SW_VOLTAGE_ENABLED: Final = 1 << 4
SW_WARNING: Final = 1 << 7
SW_REMOTE: Final = 1 << 9
SW_INTERNAL_LIMIT: Final = 1 << 11

# controlword commands (bits 0..3 and 7)
CW_SHUTDOWN: Final = 0x06
CW_SWITCH_ON: Final = 0x07
CW_ENABLE_OPERATION: Final = 0x0F
CW_DISABLE_OPERATION: Final = 0x07
CW_QUICK_STOP: Final = 0x02
CW_DISABLE_VOLTAGE: Final = 0x00
CW_FAULT_RESET: Final = 0x80


def statusword(state: DriveState, *, internal_limit: bool = False, warning: bool = False) -> int:
    """The 0x6041 value of ``state`` (remote bit set: the drive obeys the bus)."""
    sw = _STATUS_BITS[state] | SW_REMOTE
    if state in (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON,
                 DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE,
                 DriveState.FAULT_REACTION_ACTIVE):
        sw |= SW_VOLTAGE_ENABLED
    if internal_limit:
        sw |= SW_INTERNAL_LIMIT
    if warning:
        sw |= SW_WARNING
    return sw


def decode_statusword(sw: int) -> DriveState:
    """The state a 0x6041 value reports (CiA 402 masks)."""
    for mask, value, state in _DECODE:
        if sw & mask == value:
            return state
    raise ValueError(f"statusword 0x{sw:04X} matches no CiA 402 state")


def transition(state: DriveState, cw: int, prev_cw: int) -> tuple[DriveState, int | None]:
    """Apply controlword ``cw`` (the previous one ``prev_cw``, for the fault-reset edge)
    -> (new state, transition number or None). Faults (13) and the automatic transitions
    (0, 1, 12 after the ramp, 14) are the drive's, not the controlword's."""
    S = DriveState
    if state is S.FAULT:
        if cw & CW_FAULT_RESET and not prev_cw & CW_FAULT_RESET:
            return S.SWITCH_ON_DISABLED, 15
        return state, None
    if state in (S.NOT_READY_TO_SWITCH_ON, S.FAULT_REACTION_ACTIVE):
        return state, None
    if cw & CW_FAULT_RESET:   # bit 7 set outside Fault: no device control command
        return state, None
    disable_voltage = not cw & 0x02
    quick_stop = (cw & 0x06) == 0x02
    shutdown = (cw & 0x07) == 0x06
    switch_on = (cw & 0x0F) == 0x07
    enable = (cw & 0x0F) == 0x0F
    if state is S.SWITCH_ON_DISABLED:
        return (S.READY_TO_SWITCH_ON, 2) if shutdown else (state, None)
    if state is S.READY_TO_SWITCH_ON:
        if switch_on:
            return S.SWITCHED_ON, 3
        if enable:   # switch on + enable operation at once: transitions 3 and 4
            return S.OPERATION_ENABLED, 4
        if disable_voltage or quick_stop:
            return S.SWITCH_ON_DISABLED, 7
        return state, None
    if state is S.SWITCHED_ON:
        if enable:
            return S.OPERATION_ENABLED, 4
        if shutdown:
            return S.READY_TO_SWITCH_ON, 6
        if disable_voltage or quick_stop:
            return S.SWITCH_ON_DISABLED, 10
        return state, None
    if state is S.OPERATION_ENABLED:
        if switch_on:   # disable operation
            return S.SWITCHED_ON, 5
        if shutdown:
            return S.READY_TO_SWITCH_ON, 8
        if disable_voltage:
            return S.SWITCH_ON_DISABLED, 9
        if quick_stop:
            return S.QUICK_STOP_ACTIVE, 11
        return state, None
    if state is S.QUICK_STOP_ACTIVE:
        if disable_voltage:
            return S.SWITCH_ON_DISABLED, 12
        return state, None   # 16 is not allowed with quick stop option code 2
    raise AssertionError(state)  # pragma: no cover


def profile_of(device_type: int) -> int:
    """The device profile number (low 16 bits of 0x1000): 402 drive, 406 encoder."""
    return device_type & 0xFFFF
