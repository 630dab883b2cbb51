"""hil campaign: the shipped default campaign passes in lockstep and covers every fault kind
that runs in lockstep; violations exit 1, bad files exit 2; the logs carry the faults."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.cli import main
from hil.drives import ActuatorKind
from hil.faults.spec import BUS_KINDS, E2E_KINDS, PLANT_KINDS, PROCESS_KINDS, FaultKind
from hil.studies.campaign import load_campaign
from logs.reader import read_events

SMALL = """
name = "small"
seed = 3
[defaults]
duration_s = 0.5
bus = "virtual"

[[case]]
name = "crc"
fault = [{ kind = "corrupt", target = "SENSOR", field = "crc", start_sample = 100, count = 4 }]
expect = { completed = true, bit_identical = true, rejected_controller = { BAD_CRC = "affected" } }

[[case]]
name = "wrong-on-purpose"
bus = "none"
fault = [{ kind = "sign_flip", start_sample = 100 }]
expect = { completed = true, final_abs_angle_max_rad = 0.01 }
"""


@pytest.mark.slow
def test_default_campaign_passes_in_lockstep_and_covers_every_fault_kind(tmp_path: Path) -> None:
    camp = load_campaign("default")
    kinds = {f.kind for c in camp.cases for f in c.faults}
    assert kinds == set(FaultKind) - PROCESS_KINDS    # process kinds: the realtime campaign (vcan)
    carried = set(BUS_KINDS) - E2E_KINDS               # the bus kinds a protocol without E2E carries
    for kind in ("cia402", "odrive", "moteus"):
        on = {f.kind for c in camp.cases if c.actuator == kind for f in c.faults}
        assert on == PLANT_KINDS | carried, (kind, on ^ (PLANT_KINDS | carried))
    out = tmp_path / "default"
    rc = main(["campaign", "default", "--out", str(out), "--jobs", "2", "--quiet"])
    doc = json.loads((out / "results.json").read_text())
    failed = [(c["name"], c["error"], [ch for ch in c["checks"] if not ch["passed"]])
              for c in doc["cases"] if not c["passed"]]
    assert rc == 0 and not failed, failed
    assert doc["passed"] == len(camp.cases)
    assert "| check | expected | observed |" in (out / "report.md").read_text()
    for c in doc["cases"]:
        log = Path(c["evidence"]["log"])
        assert log.is_file(), c["name"]
        if any(a["affected"] for a in c["evidence"]["frames_affected"]) or c["bus"] == "none":
            kinds_logged = {e.kind for e in read_events(log)}
            assert "FAULT_START" in kinds_logged, c["name"]
    from logs.review import convert      # the faults show in the review (Rerun markers + text)
    spoof = next(c for c in doc["cases"] if c["name"] == "spoof-command")
    assert convert(spoof["evidence"]["log"], tmp_path / "spoof.rrd").events >= 2


def test_a_violated_expectation_exits_1_and_says_which(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "small.toml"
    f.write_text(SMALL)
    rc = main(["campaign", str(f), "--out", str(tmp_path / "o"), "--jobs", "1", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 1
    assert "PASS  crc" in out and "FAIL  wrong-on-purpose" in out
    assert "final_abs_angle_max_rad: expected <= 0.01 rad" in out
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    crc = doc["cases"][0]
    assert crc["evidence"]["controller"]["rejected"]["BAD_CRC"] == 4
    assert "VIOLATED" in (tmp_path / "o" / "report.md").read_text()


@pytest.mark.parametrize("edit, message", [
    (('field = "crc"', 'field = "crcx"'), "case[0].fault[0].field must be one of payload, crc, counter"),
    (('bus = "none"', 'bus = "none"\nmode = "realtime"'), "case[1].bus 'none': real-time campaign cases run "
     "hil emulate and hil control as two processes on SocketCAN"),
    (('{ kind = "sign_flip", start_sample = 100 }', '{ kind = "node_stop", target = "plant", start_s = 0.1, '
      'duration_s = 0.2 }'), "case[1].fault[0].kind node_stop acts on a process or the interface: it needs "
     "case[1].mode = 'realtime'"),
    (('bus = "none"\nfault = [{ kind = "sign_flip", start_sample = 100 }]', 'bus = "socketcan:vcan0"\n'
      'mode = "realtime"\nfault = [{ kind = "node_kill", target = "plant", start_sample = 100 }]'),
     "case[1].fault[0]: kind node_kill is positioned by time"),
    (('completed = true, final', 'no_crash = true, final'), "case[1].expect.no_crash needs mode = 'realtime'"),
    (('bus = "none"', 'bus = "socketcan:vcan0"\nmode = "realtime"\nwatchdog_ms = 300'),
     "case[1].watchdog_ms must be at most 100 in real time"),
    (('completed = true, final', 'plant_fault_within_ms = [200, 100], final'),
     "case[1].expect.plant_fault_within_ms must be a number of ms >= 0 or [min, max]"),
    (('bit_identical = true', 'bit_identical = 1'), "case[0].expect.bit_identical must be true or false"),
    (('completed = true, final', 'completd = true, final'), "unknown key case[1].expect.completd"),
    (('bus = "none"', 'bus = "none"\nactuator = "stepper"'),
     "case[1].actuator must be one of bench, cia402, odrive, moteus, got 'stepper'"),
    (('name = "crc"', 'name = "crc"\nactuator = "odrive"'), "case[0].fault[0].target 'SENSOR' is not a frame "
     "of actuator.kind 'odrive' (its frames: Set_Input_Torque, Get_Encoder_Estimates"),
    (('bus = "none"', 'bus = "none"\nactuator = ["moteus", "moteus"]'),
     "case[1].actuator must be a kind or a list of distinct kinds"),
    (('start_sample = 100 }]\nexpect = { completed = true, final',
      'start_sample = 100 }, { kind = "drop", target = "SENSOR" }]\nexpect = { completed = true, final'),
     "case[1].fault[1].kind drop needs a bus"),
])
def test_bad_campaign_files_exit_2_naming_the_field(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                     edit: tuple[str, str], message: str) -> None:
    f = tmp_path / "bad.toml"
    assert edit[0] in SMALL
    f.write_text(SMALL.replace(edit[0], edit[1], 1))
    rc = main(["campaign", str(f), "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and message in err, err
    assert not (tmp_path / "o").exists()     # nothing ran


def test_plant_faults_on_every_actuator_kind_over_its_own_protocol(tmp_path: Path) -> None:
    """A case whose actuator is a list runs once per kind, both nodes on the virtual bus in the
    kind's protocol; the encoder giving no value once: no measurement, the controller times out
    (CiA 402's emulator used to crash on it), nothing non-finite or clamped on the bus."""
    f = tmp_path / "act.toml"
    f.write_text("""
name = "act"
[defaults]
duration_s = 0.4
bus = "virtual"
actuator = ["bench", "cia402", "odrive", "moteus"]
[[case]]
name = "nan"
sensor_timeout_ms = 300
fault = [{ kind = "sensor_nan", start_sample = 200, count = 1 }]
expect = { completed = false, invalid_samples = 1, values_clamped = 0, controller_fault = "SENSOR_TIMEOUT" }
[[case]]
name = "offset"
fault = [{ kind = "sensor_offset", start_sample = 200, value = 0.02 }]
expect = { completed = true, ise_ratio_min = 1.001 }
""")
    camp = load_campaign(str(f))
    assert [c.name for c in camp.cases] == [f"{n}-{k}" for n in ("nan", "offset")
                                            for k in ("bench", "cia402", "odrive", "moteus")]
    rc = main(["campaign", str(f), "--out", str(tmp_path / "o"), "--jobs", "2", "--quiet"])
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    failed = [(c["name"], c["error"], [ch for ch in c["checks"] if not ch["passed"]])
              for c in doc["cases"] if not c["passed"]]
    assert rc == 0 and not failed, failed
    by = {c["name"]: c for c in doc["cases"]}
    assert {by[f"offset-{k}"]["actuator"] for k in ("bench", "cia402", "odrive", "moteus")} == \
        {"bench", "cia402", "odrive", "moteus"}
    # each kind's reference is its own fault-free run: the ISE ratios differ by protocol scaling
    refs = {by[f"offset-{k}"]["evidence"]["ise_fault_free"] for k in ("bench", "cia402", "odrive", "moteus")}
    assert len(refs) >= 3, refs
    assert by["nan-moteus"]["evidence"]["controller"]["rejected"] == {"IMPLAUSIBLE": 1}


@pytest.mark.parametrize("kind", [k.value for k in ActuatorKind])
def test_the_monitors_t0_is_each_protocols_setpoint_frame(kind: str) -> None:
    """hil.drives.wire_frames' origin (t = 0 of a real-time case) is the id of the frame the controller's
    drive sends as its set-point in real time (CiA 402's needs a bring-up: its RPDO1 is the
    drive's node id + 0x200, one of its own ids)."""
    from hil.drives import ActuatorConfig, controller_drive, wire_frames
    cfg = ActuatorConfig(kind=ActuatorKind(kind))
    drive = controller_drive(cfg, 0.004, 5)
    sid = wire_frames(cfg, lockstep=False).origin_id
    if cfg.kind is ActuatorKind.CIA402:
        assert sid == 0x200 + cfg.node_id and sid in drive.own_ids
    else:
        assert [f[0] for f in drive.setpoint(1.0, 0)] == [sid]


def test_the_realtime_campaign_covers_every_actuator_with_process_faults() -> None:
    camp = load_campaign("realtime")
    for kind in ActuatorKind:
        faults = {f.kind for c in camp.cases if c.actuator == kind.value for f in c.faults}
        assert {FaultKind.NODE_KILL, FaultKind.BUS_DOWN} <= faults, kind
