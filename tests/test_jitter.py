"""hil jitter / hil soak: the tool, not the machine (issue 11, item 4).

Statistics are consistent (min <= median <= p99 <= p99.9 <= max, counts add up), cyclictest's
output is parsed (a real capture in tests/data), frame accounting finds what was dropped,
duplicated or reordered, --budget fails a budget that must fail and passes one that must pass,
and every stage runs. No test bounds a time.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.cli import main
from hil.cycle import CycleTiming
from hil.errors import ConfigError
from hil.studies.histogram import Histogram
from hil.studies.jitter import (
    Budget,
    CycleProbe,
    JitterParams,
    Stage,
    TimedController,
    parse_cyclictest,
    transit_histogram,
)
from hil.studies.sequence import EVENT_MEMORY, SequenceTracker, on_the_bus

DATA = Path(__file__).resolve().parent / "data"
P = 1_000_000
ORDER = ("min", "median", "p99", "p99.9", "max")


def ordered(s: dict[str, float]) -> bool:
    return all(s[a] <= s[b] for a, b in zip(ORDER, ORDER[1:]))


# ------------------------------------------------------------------------ statistics

@settings(deadline=None, max_examples=60)   # no time bound: the machine may be loaded
@given(st.lists(st.integers(min_value=0, max_value=30_000_000), min_size=1, max_size=400))
def test_histogram_stats_are_ordered_and_count_everything(values: list[int]) -> None:
    h = Histogram(range_us=20_000)
    for v in values:
        h.add(v)
    s = h.stats()
    assert s is not None and ordered(s)
    assert s["n"] == len(values) == sum(h.counts) + h.overflow
    assert s["min"] == min(values) / 1e3 and s["max"] == max(values) / 1e3
    # nearest rank on 1 us bins, inside [min, max]
    us = np.sort(np.asarray(values) // 1000)
    for name, q in (("median", 0.5), ("p99", 0.99)):
        rank = max(1, int(np.ceil(q * len(us))))
        want = us[rank - 1] if us[rank - 1] < 20_000 else max(values) / 1e3
        assert s[name] == pytest.approx(min(max(float(want), s["min"]), s["max"]))


def test_empty_histogram_has_no_stats() -> None:
    assert Histogram().stats() is None


def test_cyclictest_output_is_parsed() -> None:
    text = (DATA / "cyclictest-q-t1-h20000.txt").read_text()
    h = parse_cyclictest(text)
    s = h.stats()
    assert s is not None and ordered(s)
    assert h.n == 2000 == sum(h.counts) + h.overflow     # the capture's "# Total"
    assert (s["min"], s["max"]) == (3.0, 6987.0)          # its Min / Max Latencies
    assert s["median"] == 7.0       # bins 3..6 hold 909 of 2000, so rank 1000 lies in bin 7
    assert h.counts[7] == 679 and h.counts[6987] == 1


def test_cyclictest_histogram_overflow_and_bad_output() -> None:
    text = "# Histogram\n000001 000003\n# Total: 000000003\n# Min Latencies: 00001\n" \
           "# Max Latencies: 25000\n# Histogram Overflows: 00002\n"
    h = parse_cyclictest(text, range_us=10)
    assert h.n == 5 and h.overflow == 2 and h.stats()["max"] == 25000.0  # type: ignore[index]
    with pytest.raises(ValueError, match="Total"):
        parse_cyclictest(text.replace("Total: 000000003", "Total: 000000004"))
    with pytest.raises(ValueError, match="not cyclictest"):
        parse_cyclictest("hello\n")


# ------------------------------------------------------------------------ the breakdown

class FakeTap:
    def __init__(self, cycles: list[tuple[int, int | None, int | None, int | None]]) -> None:
        self.cycles = cycles

    def take_cycle(self) -> tuple[int, int | None, int | None, int | None]:
        return self.cycles.pop(0)


def test_breakdown_parts_add_up_to_the_latency_and_overruns_get_a_cause() -> None:
    # (due, woke, stamp, poll_ns, t_enter, t_exit, send_start, t2, overrun)
    rows = [(1000, 1010, 500, 5, 1030, 1080, 1090, 1100, False),
            (2000, 2012, 2020, 3, 2040, 2090, 2095, 2099, False),   # SENSOR came in the drain
            (3000, 3900, None, 0, 3950, 3990, 3995, 4100, True),    # late wake, no new SENSOR
            (4000, 4001, 3000, 1, 4002, 5500, 5501, 5510, True),    # a long step
            (6000, 6005, 6900, 2, 6910, 6950, 6955, 7010, True)]    # the reply came late
    tap = FakeTap([(r[3], r[2], 7 if r[2] else None, r[6]) for r in rows])
    ctl = TimedController(SimpleNamespace(), lambda: 0)
    probe = CycleProbe(tap, ctl, keep_samples=True)
    for due, woke, stamp, _, t_in, t_out, _, t2, over in rows:
        ctl.t_enter, ctl.t_exit = t_in, t_out
        probe(SimpleNamespace(timing=CycleTiming(due, woke, stamp or 0, t2, t_out - t_in, over)))
    assert probe.cycles == 5 and probe.stale == 1 and probe.s2c.n == 4
    assert all(h.n == 4 for h in probe.parts.values())
    parts_sum = sum(h.sum_ns for h in probe.parts.values())
    assert parts_sum == probe.s2c.sum_ns == (1100 - 500) + (2099 - 2020) + (5510 - 3000) \
        + (7010 - 6900)
    assert probe.parts["receive_wait"].sum_ns == 510 + 0 + 1001 + 0
    assert dict(probe.causes) == {"wake": 1, "step": 1, "reply": 1}
    assert probe.samples == [(7, 500), (7, 2020), (7, 3000), (7, 6900)]


def test_transit_matches_each_stamp_to_the_latest_send_of_its_sample() -> None:
    sent = np.array([[1, 100], [2, 200], [1, 65_536_100]])   # sample 1 again after a wrap
    h = transit_histogram(sent, [(1, 130_000), (2, 250_000), (1, 65_600_000)])
    assert (h.n, h.min_ns, h.max_ns, h.sum_ns) == (3, 63_900, 249_800, 129_900 + 249_800 + 63_900)


# ------------------------------------------------------------------------ frame accounting

def feed(tr: SequenceTracker, seqs: list[int], t0: int = 0) -> None:
    for i, s in enumerate(seqs):
        tr.feed(s & 0xFFFF, t0 + i * P)


def test_tracker_counts_lost_duplicated_out_of_order_late_across_the_wrap() -> None:
    tr = SequenceTracker(P)
    # (sample mod 65536, arrival): on the sender's grid (+10 ns of transit) unless noted
    frames = [(s, s * P + 10) for s in range(65_530, 65_536)]
    frames += [(0, 65_536 * P + 10), (1, 65_537 * P + 10),
               (3, 65_539 * P + 10), (2, 65_539 * P + 500),     # 2 overtaken by 3: late
               (2, 65_539 * P + 600),                           # a duplicate
               (6, 65_542 * P + 10),                            # 4 and 5 lost
               (7, 65_543 * P + 3 * P)]                         # 7 three periods late
    for s, t in frames:
        tr.feed(s, t)
    d = tr.as_dict()
    assert d == {"expected": 14, "received": 12, "lost": 2, "duplicated": 1, "out_of_order": 1,
                 "late": 2}
    assert d["received"] + d["lost"] == d["expected"]


def test_long_gaps_become_final_losses_without_growing_memory() -> None:
    tr = SequenceTracker(P)
    feed(tr, [0, 10_000] + list(range(10_001, 20_000)))
    assert tr.lost == 9_999 and len(tr._missing) == 0


def test_what_the_sender_never_sent_is_not_lost_on_the_bus() -> None:
    sender, receiver = SequenceTracker(P), SequenceTracker(P)
    sent = [0, 1, 2, 5, 6, 7, 7, 8, 8]         # slots 3-4 skipped, 7 and 8 repeated
    for i, s in enumerate(sent):
        sender.feed(s, i * P)
        if i != 4:                             # 6 lost on the way
            receiver.feed(s, i * P + 10)
    d = on_the_bus(receiver.window(), sender.events())
    assert (d["lost"], d["duplicated"], d["not_sent_by_sender"], d["repeated_by_sender"]) == (1, 0, 2, 2)
    assert d["sender_accounted"] and d["expected"] == 9 - 2


def test_sender_events_past_the_event_memory_still_account_the_window() -> None:
    """A guest soak's controller skipped 844 052 slots in an hour: more gap events than the
    sender keeps. The first and last halves are kept and the middle summed, so a receiver whose
    window starts and ends among the kept ones is accounted exactly (before 2026-12-25 the
    sender's record was cut at 100 000 events and the raw counts failed the soak); a window end
    inside the summed middle keeps the raw counts and says so."""
    def run(stop_at: int) -> dict[str, object]:
        sender, receiver = SequenceTracker(P), SequenceTracker(P)
        for i in range(120_000):                  # every other number skipped by the sender
            seq, t = (2 * i) % 65536, 2 * i * P
            sender.feed(seq, t)
            if 10 <= i < stop_at and i != 70_000:   # 70 000: lost on the way
                receiver.feed(seq, t + 10)
        assert len(sender.gaps) == 119_999 > EVENT_MEMORY
        return on_the_bus(receiver.window(), sender.events())

    d = run(120_000 - 10)
    assert d["sender_accounted"] and (d["lost"], d["not_sent_by_sender"]) == (1, 120_000 - 21)
    d = run(60_000)
    assert not d["sender_accounted"] and d["lost"] > 50_000


# ------------------------------------------------------------------------ settings
# ------------------------------------------------------------------------ settings

def test_budget_parses_and_checks_both_ways() -> None:
    b = Budget.parse("p99_us=100, max_us=2000,overruns=0")
    rows = b.check({"p99_us": 50.0, "max_us": 2500.0, "overruns": 0.0})
    assert [r["ok"] for r in rows] == [True, False, True]
    assert not Budget.parse("lost=0").check({})[0]["ok"]          # not measured: fails
    for bad, word in (("p99=1", "unknown key 'p99'"), ("p99_us=x", "p99_us must be a number"),
                      ("p99_us", "KEY=VALUE"), ("max_us=-1", "max_us must be a number >= 0"),
                      (" , ", "empty")):
        with pytest.raises(ConfigError, match=word):
            Budget.parse(bad)


def test_params_name_the_bad_field() -> None:
    with pytest.raises(ConfigError, match="--seconds"):
        JitterParams(P, 0.0)
    with pytest.raises(ConfigError, match="--phase"):
        JitterParams(P, 1.0, phase=1.0)
    with pytest.raises(ConfigError, match="period_ns"):
        JitterParams(10, 1.0)


@pytest.mark.parametrize("argv, word", [
    (["jitter", "--stages", "bare,nope"], "unknown stage 'nope'"),
    (["jitter", "--budget", "p99=3"], "unknown key"),
    (["jitter", "--seconds", "-1"], "--seconds"),
    (["soak", "--duration", "soon"], "--duration"),
    (["soak", "--duration", "2s", "--drop-sensor", "5000"], "--drop-sensor must be in 0..1999"),
    (["jitter", "--rt-priority", "fast"], "--rt-priority"),
])
def test_bad_input_exits_2_naming_the_field(argv: list[str], word: str,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert word in err and "Traceback" not in err


# ------------------------------------------------------------------------ the stages run

def read(out: Path) -> dict:
    return json.loads((out / "jitter.json").read_text())


def test_bare_stage_and_budget_both_ways(tmp_path: Path) -> None:
    base = ["jitter", "--stages", "bare", "--seconds", "0.3", "--rt-priority", "off", "--quiet"]
    assert main([*base, "--out", str(tmp_path / "a"), "--budget", "max_us=0"]) == 1
    doc = read(tmp_path / "a")
    st_ = doc["stages"]["bare"]
    assert ordered(st_["lateness_us"]) and st_["lateness_us"]["n"] == st_["cycles"]
    assert st_["cycles"] + st_["skipped_slots"] == 300       # every slot run or skipped
    assert doc["budget"]["ok"] is False and doc["budget"]["rows"][0]["measured"] > 0
    assert main([*base, "--out", str(tmp_path / "b"), "--budget",
                 "max_us=1e9,p99_us=1e9,overruns=1e9"]) == 0
    assert read(tmp_path / "b")["budget"]["ok"] is True
    csv = (tmp_path / "b" / "histograms.csv").read_text().splitlines()
    assert csv[0] == "stage,metric,bin_us,count"
    assert sum(int(r.split(",")[3]) for r in csv[1:]) == read(tmp_path / "b")["stages"]["bare"]["cycles"]
    assert (tmp_path / "b" / "histograms.png").stat().st_size > 0


@pytest.mark.skipif(shutil.which("cyclictest") is None, reason="cyclictest (rt-tests) not installed")
def test_cyclictest_stage_runs_and_gives_the_ratio(tmp_path: Path) -> None:
    assert main(["jitter", "--stages", "cyclictest,bare", "--seconds", "0.3", "--rt-priority",
                 "off", "--quiet", "--out", str(tmp_path)]) == 0
    doc = read(tmp_path)
    ct = doc["stages"]["cyclictest"]
    assert ct["cycles"] == ct["lateness_us"]["n"] == 300 and ordered(ct["lateness_us"])
    r = doc["p99_over_cyclictest"]["bare"]
    assert r == pytest.approx(doc["stages"]["bare"]["lateness_us"]["p99"] / ct["lateness_us"]["p99"])


def test_missing_cyclictest_is_said_clearly(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("PATH", str(tmp_path))            # no cyclictest on PATH
    assert main(["jitter", "--stages", "cyclictest", "--out", str(tmp_path)]) == 2
    assert "apt-get install rt-tests" in capsys.readouterr().err
    # by default the stage is left out, with the same words, and the rest runs
    assert main(["jitter", "--stages", "bare", "--seconds", "0.1", "--quiet", "--rt-priority", "off",
                 "--out", str(tmp_path / "x")]) == 0


netns = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("unshare") is None,
                           reason="needs root and unshare for the private network namespace")


@pytest.mark.slow
@netns
def test_echo_and_closed_loops_run_with_their_breakdown(tmp_path: Path) -> None:
    assert main(["jitter", "--stages", "echo,closed", "--seconds", "1", "--rt-priority", "off",
                 "--fallback", "netns", "--quiet", "--out", str(tmp_path)]) == 0
    doc = read(tmp_path)
    for name in ("echo", "closed"):
        s = doc["stages"][name]
        assert ordered(s["lateness_us"]) and ordered(s["sensor_to_command_us"])
        n = s["sensor_to_command_us"]["n"]
        assert n + s["stale_sensor_cycles"] == s["cycles"] == s["lateness_us"]["n"]
        assert all(p["n"] == n for p in s["breakdown_us"].values())
        assert s["transit_us"]["n"] > 0
        assert sum(s["overrun_causes"].values()) == s["overruns"]
    from logs.reader import read_cycles
    assert len(read_cycles(tmp_path / "jitter.mcap")["cycle"]) > 0    # hil review reads it


@pytest.mark.slow
@netns
@pytest.mark.parametrize("actuator", ["cia402", "odrive", "moteus"])
def test_the_closed_loop_runs_on_every_actuator_with_its_own_frames(tmp_path: Path,
                                                                    actuator: str) -> None:
    """The closed stage runs the actuator's own emulator (the CiA 402 drive + encoder, the
    ODrive, the moteus servo on CAN FD), and the breakdown follows that protocol's measurement
    and set-point frames: every cycle that stepped on a new measurement is in it."""
    assert main(["jitter", "--actuator", actuator, "--stages", "closed", "--seconds", "1",
                 "--rt-priority", "off", "--fallback", "netns", "--quiet",
                 "--out", str(tmp_path)]) == 0
    s = read(tmp_path)["stages"]["closed"]
    n = s["sensor_to_command_us"]["n"]
    assert n > s["cycles"] // 2 and ordered(s["sensor_to_command_us"])
    assert n + s["stale_sensor_cycles"] == s["cycles"]
    assert all(p["n"] == n for p in s["breakdown_us"].values())
    assert sum(s["overrun_causes"].values()) == s["overruns"]


@pytest.mark.slow
@netns
def test_a_soak_on_a_protocol_without_sample_numbers_claims_no_frame_count(tmp_path: Path) -> None:
    """CiA 402 carries no sample numbers: the soak runs, keeps no zero-frame table that would
    pass a lost-frame check it cannot make, and says why."""
    rc = main(["soak", "--actuator", "cia402", "--duration", "2s", "--timeout-ms", "10000",
               "--rt-priority", "off", "--fallback", "netns", "--quiet", "--out", str(tmp_path)])
    doc = json.loads((tmp_path / "soak.json").read_text())
    assert rc == 0 and doc["loop"]["cycles"] > 0
    assert not doc["loop"].get("frames")
    assert [r["key"] for r in doc["budget"]["rows"]] == ["log_dropped", "incomplete"]
    assert doc["budget"]["rows"][0]["measured"] == 0.0 and doc["log_summary"].startswith("log: ")
    assert any("not counted" in n for n in doc["loop"]["notes"])


@pytest.mark.slow
@netns
def test_soak_detects_frames_dropped_on_purpose(tmp_path: Path) -> None:
    rc = main(["soak", "--duration", "3s", "--progress-s", "1",
               "--drop-sensor", "200", "--drop-command", "300", "--timeout-ms", "10000",
               "--fallback", "netns",
               "--quiet", "--out", str(tmp_path)])
    doc = json.loads((tmp_path / "soak.json").read_text())
    frames = doc["loop"]["frames"]
    assert frames["dropped_on_purpose"] == {"COMMAND": 1, "SENSOR": 1}
    sensor = frames["SENSOR (received by the controller)"]
    command = frames["COMMAND (received by the plant)"]
    assert sensor["lost"] >= 1 and command["lost"] >= 1
    assert rc == 1 and doc["budget"]["ok"] is False
    assert len(doc["series"]) >= 2 and (tmp_path / "soak.csv").exists()


def test_a_soak_fails_when_its_log_dropped_cycles(tmp_path: Path) -> None:
    """The soak's log check reads the log's own end record: a writer that fell behind (here a
    queue of 4 items fed 400 at once) fails it, naming the counts; an unfinalised log fails too."""
    from controller.model_file import load_model, model_to_dict
    from hil.studies.jitter import Budget
    from hil.studies.soak import log_dropped
    from logs.recorder import Recorder
    from logs.testing import synthetic_records

    path = tmp_path / "soak.mcap"
    rec = Recorder(path, config_doc={"name": "t"}, model_doc=model_to_dict(load_model(None)),
                   controller_kind="afwnc", n_theta_f=5, n_theta_g=5, queue_size=4)
    for r in synthetic_records(400, seed=1):
        rec.cycle(r)
    st = rec.close()
    assert st.dropped_cycles > 0
    n, line = log_dropped(path)
    assert n == st.dropped_cycles and f"dropped {st.dropped_cycles} cycles" in line
    assert Budget((("log_dropped", 0.0),)).check({"log_dropped": n})[0]["ok"] is False
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])     # cut: not finalised
    assert log_dropped(path)[0] is None


def test_a_dropped_command_stays_lost_when_the_controller_repeats_it() -> None:
    """A controller re-sends its last COMMAND when no new SENSOR came: the drop rule drops
    that sample's repeats too, so the plant sees the gap (under load a repeat had delivered
    the dropped sample and the soak counted nothing lost)."""
    from hil.protocol import COMMAND_ID, Command, Mode, decode, encode_command
    from hil.studies.sequence import DropRule, Tap

    class Wire:
        name = "wire"
        stats = None

        def __init__(self) -> None:
            self.cycles: list[int] = []

        def send(self, arbitration_id: int, data: bytes, deadline_ns: int | None = None) -> bool:
            self.cycles.append(decode(arbitration_id, data).cycle)   # type: ignore[union-attr]
            return True

    wire = Wire()
    tap = Tap(wire, lambda: 0, period_ns=P, drop=DropRule(COMMAND_ID, 3))   # type: ignore[arg-type]
    counter = 0
    for cycle in (0, 1, 2, 3, 3, 3, 4, 5, 5, 6):      # 3 answered three times, 5 twice
        r = encode_command(Command(1.0, Mode.RUN, cycle, counter % 16))
        counter += 1
        assert tap.send(r.arbitration_id, r.data)      # the node believes each was sent
    assert wire.cycles == [0, 1, 2, 4, 5, 5, 6]
    assert tap.dropped_on_purpose == 1
