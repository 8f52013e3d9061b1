"""The supervisor's own rules, each pinned by a test that fails when the rule breaks.

Which signals become a controlled stop and which are left as the parent set them; the trip
markers the flight recorder and the streams see (the last MAX_TRIP_MARKS, in order); the
``flight_recorder_failed`` event's fields, truncated as documented; the ``free_run`` warning.
The real Daemon runs in this process on the lock-step simulated backend (the fixture of
tests/test_safety_rules.py), so the whole file runs in seconds and the mutation run
(tools/mutation/targets.toml, target daemon.supervisor) uses it for every mutant.
"""

from __future__ import annotations

import os
import signal

import pytest

from drivers.base import ConversionTimeout
from pendctl.daemon import supervisor
from pendctl.daemon.supervisor import IF_DEFAULT, MAX_TRIP_MARKS, STOP_SIGNALS
from tests import test_safety_rules
from tests.test_safety_rules import _events

daemon_in_process = test_safety_rules.daemon_in_process  # its fixture: the real Daemon in process

SIGPIPE, SIGXFSZ = signal.SIGPIPE, signal.SIGXFSZ


@pytest.fixture
def dispositions():
    """Put back every disposition a test changes (the stop signals and the two IF_DEFAULT)."""
    sigs = (*STOP_SIGNALS, *IF_DEFAULT)
    before = {s: signal.getsignal(s) for s in sigs}
    yield
    for s, h in before.items():
        signal.signal(s, h if h is not None else signal.SIG_DFL)


def _handled(d, old: dict) -> set[int]:
    """The signals whose handler is now the daemon's."""
    return {s for s in old if signal.getsignal(s) == d._on_signal}


# ============================================================================ signals
def test_every_stop_signal_is_handled_and_pipe_and_xfsz_ignored_by_the_parent_stay_ignored(
        daemon_in_process, dispositions):
    signal.signal(SIGPIPE, signal.SIG_IGN)  # as CPython sets them at start-up
    signal.signal(SIGXFSZ, signal.SIG_IGN)
    d, _, _ = daemon_in_process()
    old = d._handle_signals()
    try:
        assert set(old) == set(STOP_SIGNALS), sorted(set(old) ^ set(STOP_SIGNALS))
        assert _handled(d, old) == set(STOP_SIGNALS)
        assert signal.getsignal(SIGPIPE) is signal.SIG_IGN
        assert signal.getsignal(SIGXFSZ) is signal.SIG_IGN
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def test_pipe_or_xfsz_at_its_default_action_becomes_a_controlled_stop(daemon_in_process, dispositions):
    # PIPE ignored (the first of the two), XFSZ at its default: XFSZ is still looked at
    signal.signal(SIGPIPE, signal.SIG_IGN)
    signal.signal(SIGXFSZ, signal.SIG_DFL)
    d, _, _ = daemon_in_process()
    old = d._handle_signals()
    try:
        assert set(old) == {*STOP_SIGNALS, SIGXFSZ}
        assert old[SIGXFSZ] is signal.SIG_DFL  # what is put back
        assert signal.getsignal(SIGXFSZ) == d._on_signal
        assert signal.getsignal(SIGPIPE) is signal.SIG_IGN
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    signal.signal(SIGPIPE, signal.SIG_DFL)
    d, _, _ = daemon_in_process()
    old = d._handle_signals()
    try:
        assert {SIGPIPE, SIGXFSZ} <= _handled(d, old)
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def test_a_python_handler_the_embedder_put_on_pipe_or_xfsz_is_left_alone(daemon_in_process, dispositions):
    seen = []

    def mine(signum, _frame):
        seen.append(signum)

    signal.signal(SIGPIPE, mine)
    signal.signal(SIGXFSZ, mine)
    d, _, _ = daemon_in_process()
    old = d._handle_signals()
    try:
        assert SIGPIPE not in old and SIGXFSZ not in old
        assert signal.getsignal(SIGPIPE) is mine and signal.getsignal(SIGXFSZ) is mine
        assert _handled(d, old) == set(STOP_SIGNALS)
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def test_a_signal_this_platform_cannot_catch_is_skipped_and_the_rest_still_handled(
        daemon_in_process, dispositions, monkeypatch):
    # SIGKILL: signal.signal refuses it (OSError, EINVAL); 0: out of range (ValueError). Both
    # first, so a loop that gave up on them would leave every real stop signal unhandled.
    with pytest.raises(OSError):
        signal.signal(signal.SIGKILL, signal.SIG_DFL)
    with pytest.raises(ValueError):
        signal.getsignal(0)
    monkeypatch.setattr(supervisor, "STOP_SIGNALS", (int(signal.SIGKILL), 0, *STOP_SIGNALS))
    d, _, _ = daemon_in_process()
    old = d._handle_signals()
    try:
        assert set(old) == set(STOP_SIGNALS) and _handled(d, old) == set(STOP_SIGNALS)
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@pytest.mark.slow
def test_xfsz_delivered_at_its_default_action_stops_the_daemon_at_the_null(daemon_in_process, dispositions):
    """End to end in process: a signal the kernel would kill with is a controlled stop."""
    signal.signal(SIGXFSZ, signal.SIG_DFL)
    d, be, log = daemon_in_process(stop_after=200_000)

    def on_read(n):
        if n == 20:
            assert signal.getsignal(SIGXFSZ) == d._on_signal  # else the kill below would kill us
            os.kill(os.getpid(), SIGXFSZ)

    be.on_read = on_read
    assert d.run() == 128 + SIGXFSZ  # not a clean signal to systemd: 128 + n
    assert d.stop_signal == SIGXFSZ and d.stop_reason == "SIGXFSZ"
    stopped = [e for e in _events(log) if e["event"] == "stopped"]
    assert stopped and stopped[0]["signal"] == "SIGXFSZ" and stopped[0]["valve_v"] == be.null
    assert be.calls[-3:] == ["safe", "close", "safe"] and be.rig.valve_v == be.null
    assert signal.getsignal(SIGXFSZ) is signal.SIG_DFL  # given back


# ============================================================================ trip markers
def test_trip_marks_keep_exactly_the_last_max_trip_marks_in_order(daemon_in_process, tmp_path):
    blocker = tmp_path / "a-file"  # the recorder fails fast (and its failure is not the point)
    blocker.write_text("")
    d, _, _ = daemon_in_process(f"daemon.flight_recorder_dir={blocker}/x")
    d._build()
    latch = d.cycle.latch
    want = []
    for n in range(1, MAX_TRIP_MARKS + 8):
        latch.reset()  # as pendctl reset would, without the wait for a good reading
        d.cycle.t = 0.25 * n
        d.cycle.trip(f"r{n}", {})
        d.on_trip(latch.count)
        want.append((latch.count, 0.25 * n, f"r{n}"))
        assert d.trip_marks == want[-MAX_TRIP_MARKS:], (n, len(d.trip_marks))
    assert len(d.trip_marks) == MAX_TRIP_MARKS and d.trip_marks[0] == (8, 2.0, "r8")


@pytest.mark.slow
def test_the_flight_recording_is_given_the_trip_marks_it_falls_on(daemon_in_process):
    d, be, _ = daemon_in_process(stop_after=400)
    be.fail_read[300] = ConversionTimeout("DRDY stuck")
    assert d.run() == 0
    assert d.trip_marks == [(1, d.cycle.latch.t, "conversion_timeout")]
    (path,) = d.recorder.written
    text = open(path).read()  # noqa: SIM115
    assert "conversion_timeout" in text.splitlines()[-1]


# ============================================================================ a failing recorder
@pytest.mark.slow
def test_recorder_failure_fields_are_the_folder_and_the_oss_words_truncated_to_200(
        daemon_in_process, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    deep = blocker / ("d" * 120) / ("e" * 120)  # the folder's name alone is > 200 characters
    d, be, log = daemon_in_process(f"daemon.flight_recorder_dir={deep}", stop_after=2000)
    be.fail_read[2] = ConversionTimeout("DRDY stuck")
    assert d.run() == 0
    (failed,) = [e for e in _events(log) if e["event"] == "flight_recorder_failed"]
    assert len(str(deep)) > 200
    assert failed["dir"] == str(deep)[:200] and len(failed["dir"]) == 200
    assert failed["error"] == "Not a directory" and failed["trip"] == 1


@pytest.mark.slow
def test_a_recorder_that_fails_with_a_bug_is_reported_with_its_repr_truncated_to_200(daemon_in_process):
    # a bug, not the disk: no OS words to give, so the exception's repr; fault injected by
    # replacing dump (no real input makes the recorder raise this)
    d, be, log = daemon_in_process(stop_after=2000)
    be.fail_read[2] = ConversionTimeout("DRDY stuck")
    d._build()
    bug = RuntimeError("x" * 300)

    def dump(*_a, **_k):
        raise bug

    d._build = lambda: None  # keep the recorder below through run()
    d.recorder.dump = dump  # type: ignore[method-assign]
    assert d.run() == 0
    (failed,) = [e for e in _events(log) if e["event"] == "flight_recorder_failed"]
    assert failed["error"] == repr(bug)[:200] and len(failed["error"]) == 200
    # an OSError without OS words (strerror None): its repr too, not "None"
    d, be, log = daemon_in_process(stop_after=2000)
    be.fail_read[2] = ConversionTimeout("DRDY stuck")
    d._build()
    bare = OSError("no strerror here")
    d.recorder.dump = lambda *_a, **_k: (_ for _ in ()).throw(bare)  # type: ignore[method-assign]
    d._build = lambda: None
    assert d.run() == 0
    (failed,) = [e for e in _events(log) if e["event"] == "flight_recorder_failed"]
    assert failed["error"] == repr(bare)


# ============================================================================ free run
@pytest.mark.slow
def test_free_run_is_warned_about_after_the_start_and_only_with_free_run(daemon_in_process):
    d, _, log = daemon_in_process()  # the fixture runs free
    assert d.run() == 0
    names = [e["event"] for e in _events(log)]
    assert "free_run" in names and names.index("starting") < names.index("free_run")
    (warn,) = [e for e in _events(log) if e["event"] == "free_run"]
    assert warn["level"] == "warning" and "never a real rig" in warn["detail"]
    d, _, log = daemon_in_process("daemon.free_run=false", stop_after=10)
    assert d.run() == 0
    assert "free_run" not in [e["event"] for e in _events(log)]
