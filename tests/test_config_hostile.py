"""Configs a hostile (or careless) user writes: refused in one line, exit 2, fast, and never a
null at a rail. And the rule that ties check-config to start: what passes one starts.

The CLI runs as a real subprocess where the symptom is the CLI's (rc, one stderr line, no
traceback, no hang); the rest calls load_config / preflight directly.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
import types
import typing
from pathlib import Path

import pytest

from pendctl.config import Config, ValveConfig, load_config
from pendctl.config.loader import MAX_BYTES, _format_value
from pendctl.errors import ConfigError
from pendctl.preflight import preflight
from tests.conftest import CONFIG, ROOT

LAB = ROOT / "config" / "lab.yaml"
GOOD = CONFIG.read_text()


def pendctl(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pendctl", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def check(path: Path | str, *overrides: str, timeout: float = 60) -> subprocess.CompletedProcess:
    sets = [a for o in overrides for a in ("--set", o)]
    return pendctl("check-config", "--config", str(path), *sets, timeout=timeout)


def one_line_exit_2(r: subprocess.CompletedProcess, *needles: str) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    assert len(lines[0]) < 500, lines[0]
    return lines[0]


def refused(path: Path | str, *overrides: str) -> str:
    with pytest.raises(ConfigError) as err:
        load_config(path, list(overrides))
    assert len(err.value.lines) == 1, err.value.lines
    return err.value.lines[0]


def here(tmp_path: Path) -> list[str]:
    """Overrides that put the daemon's paths where this test may write."""
    return [f"daemon.socket={tmp_path / 'd.sock'}", f"daemon.flight_recorder_dir={tmp_path / 'fr'}"]


# ---------------------------------------------------------------------- 1. the valve null
@pytest.mark.parametrize("config", [CONFIG, LAB], ids=["pendulum", "lab"])
@pytest.mark.parametrize("null", ["0.0", "10.0", "0.99", "9.01", "-0.5", "11.0"])
@pytest.mark.slow
def test_a_null_at_or_near_a_rail_is_refused(config, null):
    r = check(config, f"valve.null_voltage={null}")
    one_line_exit_2(r, "config error: --set: valve.null_voltage", f"got {float(null)}")


def test_the_null_margin_is_ten_percent_of_the_configured_span():
    # a 2..8 V command span: the null must lie in [2.6, 7.4]
    assert "expected within [2.6, 7.4] V" in refused(CONFIG, "valve.min_voltage=2", "valve.max_voltage=8",
                                                      "valve.null_voltage=2.5")
    lc = load_config(CONFIG, ["valve.min_voltage=2", "valve.max_voltage=8", "valve.null_voltage=2.6"])
    assert lc.config.valve.null_voltage == 2.6


@pytest.mark.parametrize("bits", [1, 2, 3])
@pytest.mark.slow
def test_a_coarse_dac_is_refused(bits):
    one_line_exit_2(check(CONFIG, f"valve.dac_bits={bits}"), "valve.dac_bits", "[8, 16]")


@pytest.mark.parametrize("sets,written", [
    (["valve.dac_bits=8"], "5.0196"),  # code 128 of 255
    (["valve.dac_bits=10"], "5.0049"),  # code 512 of 1023
    (["valve.dac_max=9.5", "valve.max_voltage=9.5", "valve.dac_bits=8"], "4.9922"),  # code 134
])
@pytest.mark.slow
def test_a_null_the_dac_cannot_write_is_refused_naming_what_it_would_write(sets, written):
    line = one_line_exit_2(check(CONFIG, *sets), "valve.null_voltage", "got 5.0", f"{written} V")
    assert "2.44 mV" in line


@pytest.mark.slow
def test_a_null_on_a_dac_code_passes_and_the_summary_prints_the_written_null(tmp_path):
    r = check(CONFIG, *here(tmp_path))
    assert r.returncode == 0, r.stderr
    assert "null 5.0 V, written as D/A code 2048 = 5.0012 V (12 bits over [0, 10] V)" in r.stdout
    on_code = 512 * 10.0 / 1023  # exactly a 10-bit code
    r = check(CONFIG, "valve.dac_bits=10", f"valve.null_voltage={on_code!r}", *here(tmp_path))
    assert r.returncode == 0, r.stderr
    assert "written as D/A code 512 = 5.0049 V" in r.stdout


@pytest.mark.parametrize("valve", [
    {}, {"dac_bits": 16}, {"dac_min": 0.0, "dac_max": 5.0, "max_voltage": 5.0, "null_voltage": 2.5},
    {"dac_bits": 14, "null_voltage": 4.3}, {"min_voltage": 1.0, "max_voltage": 9.0, "null_voltage": 5.1},
])
def test_the_schema_null_is_what_the_card_and_the_control_path_write(valve):
    """ValveConfig.quantised_null repeats pendctl.model.quantise's rounding (config cannot import it)."""
    from pendctl.control.valve import ValveOutput
    from pendctl.model.quantise import dac_code, dac_volts

    v = ValveConfig(**valve)
    code, volts = v.quantised_null()
    assert code == dac_code(v.null_voltage, v.dac_min, v.dac_max, v.dac_bits)  # the card's safe()
    assert volts == pytest.approx(dac_volts(code, v.dac_min, v.dac_max, v.dac_bits), abs=1e-12)
    assert ValveOutput(v).null == pytest.approx(volts, abs=1e-12)  # the cycle's null


def test_the_schema_defaults_and_voltage_ranges_are_the_0_10_V_family():
    v = ValveConfig()
    assert (v.null_voltage, v.min_voltage, v.max_voltage, v.dac_min, v.dac_max) == (5.0, 0.0, 10.0, 0.0, 10.0)
    for key, bad in (("dac_max", "12"), ("dac_min", "-10"), ("min_voltage", "-1"), ("max_voltage", "10.5")):
        assert f"valve.{key}: got" in refused(CONFIG, f"valve.{key}={bad}")


# ---------------------------------------------------------------------- 2. duplicate keys
@pytest.mark.slow
def test_a_second_valve_section_is_refused_naming_both_lines(tmp_path):
    first = GOOD.splitlines().index("valve:") + 1
    path = tmp_path / "dup.yaml"
    path.write_text(GOOD + "\nvalve:\n  null_voltage: 0.0\n")
    second = len(GOOD.splitlines()) + 2
    line = one_line_exit_2(check(path))
    assert f"line {second}," in line and f"valve: duplicate key (first at line {first})" in line


@pytest.mark.slow
def test_a_duplicate_key_inside_a_section_is_refused_with_its_path(tmp_path):
    path = tmp_path / "dup.yaml"
    path.write_text(GOOD.replace("  null_voltage: 5.0", "  null_voltage: 5.0\n  null_voltage: 0.0"))
    line = one_line_exit_2(check(path))
    n = GOOD.splitlines().index(next(s for s in GOOD.splitlines() if s.startswith("  null_voltage"))) + 1
    assert f"line {n + 1}," in line and f"valve.null_voltage: duplicate key (first at line {n})" in line


def test_duplicates_in_a_set_value_and_merge_keys():
    assert "duplicate key" in refused(CONFIG, "valve={null_voltage: 5.0, null_voltage: 0.0}")
    # a merge key that a mapping then overrides is YAML's way to share defaults, not a duplicate
    lc = load_config(CONFIG, ["valve={<<: {null_voltage: 4.0, dac_bits: 12}, null_voltage: 5.0}"])
    assert lc.config.valve.null_voltage == 5.0


# ---------------------------------------------------------------------- 3. hostile files
@pytest.mark.slow
def test_a_fifo_as_config_does_not_block(tmp_path):
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    t0 = time.monotonic()
    one_line_exit_2(check(fifo, timeout=20), "is a FIFO, expected a regular file")
    assert time.monotonic() - t0 < 20


@pytest.mark.slow
def test_dev_zero_as_config_is_refused_without_reading_it():
    one_line_exit_2(check("/dev/zero", timeout=20), "/dev/zero: is a character device")


@pytest.mark.slow
def test_a_50_mb_config_is_refused_fast(tmp_path):
    big = tmp_path / "big.yaml"
    with open(big, "w") as f:
        f.write(GOOD)
        f.write(("# " + "x" * 1022 + "\n") * (50 * 1024))
    t0 = time.monotonic()
    one_line_exit_2(check(big), f"expected at most {MAX_BYTES}")
    assert time.monotonic() - t0 < 10  # the interpreter's start-up; reading it took > 10 s before


def laughs(levels: int = 9) -> str:
    """l0: [1 x 9]; l1: [*l0 x 9]; ...: 9**levels values from a few hundred bytes (indented 2)."""
    rows = ["  l0: &l0 [" + ",".join(["1"] * 9) + "]"]
    for i in range(1, levels + 1):
        rows.append(f"  l{i}: &l{i} [" + ",".join([f"*l{i - 1}"] * 9) + "]")
    return "\n".join(rows) + "\n"


@pytest.mark.parametrize("where", ["unknown section", "inside plant", "top level"])
@pytest.mark.slow
def test_billion_laughs_are_refused_fast_in_any_key(tmp_path, where):
    body = laughs()
    if where == "unknown section":
        text = GOOD + "\nextras:\n" + body
    elif where == "inside plant":
        text = GOOD.replace("plant:\n", "plant:\n" + body, 1)
    else:
        text = body.replace("  l", "l") + GOOD
    path = tmp_path / "laughs.yaml"
    path.write_text(text)
    t0 = time.monotonic()
    one_line_exit_2(check(path, timeout=30), "more than 10000 values")
    assert time.monotonic() - t0 < 10  # minutes and 3.1 GB before


def test_billion_laughs_in_a_set_value_and_a_recursive_alias():
    flat = laughs().replace("\n  ", ", ").replace("  ", "{", 1).rstrip("\n") + "}"
    assert "more than 10000 values" in refused(CONFIG, f"plant.m1={flat}")
    assert "refers to a collection that contains it" in refused(CONFIG, "plant.m1=&a [*a]")


@pytest.mark.parametrize("style", ["flow", "block"])
@pytest.mark.slow
def test_3000_deep_nesting_is_one_line_not_a_recursion_error(tmp_path, style):
    if style == "flow":
        text = GOOD + "\nextras: " + "[" * 3000 + "]" * 3000 + "\n"
    else:  # compact block sequences: "- - - ... 1" is 3000 levels on one line
        text = GOOD + "\nextras:\n  " + "- " * 3000 + "1\n"
    path = tmp_path / "deep.yaml"
    path.write_text(text)
    one_line_exit_2(check(path), "nesting deeper than 32 levels")


@pytest.mark.slow
def test_a_5000_digit_integer_is_one_line_in_a_file_and_in_set(tmp_path):
    path = tmp_path / "int.yaml"
    path.write_text(GOOD.replace("  seed: 1 ", "  seed: " + "7" * 5000 + " "))
    one_line_exit_2(check(path), "an integer of 5000 digits")
    line = one_line_exit_2(check(CONFIG, "rig.seed=" + "7" * 5000), "an integer of 5000 digits")
    assert "7" * 100 not in line


@pytest.mark.slow
def test_non_utf8_config_is_one_line(tmp_path):
    path = tmp_path / "x.yaml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR")
    one_line_exit_2(check(path), "byte 0: not UTF-8 text (0x89)")


def test_a_huge_value_is_never_printed_whole():
    line = refused(CONFIG, "plant.m1='" + "x" * 500_000 + "'")
    assert len(line) < 200 and "..." in line
    t0 = time.perf_counter()
    huge_int = 10 ** 100_000  # str() of it would raise (4300-digit limit) and cost seconds
    assert _format_value(huge_int) == "an integer of ~100000 digits"
    wide = [[[i] * 1000 for i in range(1000)]]  # a million numbers
    assert len(_format_value(wide)) <= 64
    assert len(_format_value("y" * 10_000_000)) <= 64
    assert time.perf_counter() - t0 < 1.0  # bounded work, not only bounded output


# ---------------------------------------------------------------------- 4. physical ranges
@pytest.mark.parametrize("key,value", [
    ("plant.m1", "1e300"), ("plant.tau", "1e-300"), ("controller.rate_hz", "0.01"),
    ("controller.rate_hz", "20000"), ("daemon.flight_recorder_s", "1e9"),
    ("rig.max_step_s", "1e-12"), ("limits.max_latency_ms", "1e9"), ("plant.K", "1e30"),
    ("plant.friction.stiffness", "1e15"), ("estimator.kalman.slider_noise", "1e-30"),
    ("rig.seed", "-1"), ("sensors.slider.scale", "1e-12"), ("daemon.status_interval_s", "1e-9"),
])
@pytest.mark.slow
def test_values_outside_their_physical_range_are_one_line(key, value):
    one_line_exit_2(check(CONFIG, f"{key}={value}"), f"config error: --set: {key}: got")


def _numeric_fields(model: type, prefix: str = "") -> typing.Iterator[tuple[str, typing.Any, type]]:
    from pydantic import BaseModel

    for name, info in model.model_fields.items():
        ann = info.annotation
        args = typing.get_args(ann) if typing.get_origin(ann) in (typing.Union, types.UnionType) else (ann,)
        sub = next((a for a in args if isinstance(a, type) and issubclass(a, BaseModel)), None)
        if sub is not None:
            yield from _numeric_fields(sub, f"{prefix}{name}.")
            continue
        yield f"{prefix}{name}", info, ann


def _bounds(metadata) -> tuple[bool, bool]:
    metadata = [x for m in metadata for x in getattr(m, "metadata", [m])]  # FieldInfo inside Annotated
    lo = any(getattr(m, a, None) is not None for m in metadata for a in ("ge", "gt"))
    hi = any(getattr(m, a, None) is not None for m in metadata for a in ("le", "lt"))
    return lo, hi


def test_every_numeric_key_has_a_physical_range():
    """Walks the schema: every int/float key, and every element of a numeric list, is bounded both ways."""
    unbounded = []
    for key, info, ann in _numeric_fields(Config):
        metas = [info.metadata]
        numeric = False
        union = typing.get_origin(ann) in (typing.Union, types.UnionType)
        for arg in typing.get_args(ann) if union else (ann,):
            base = typing.get_origin(arg)
            if base is list:  # list[Annotated[float, ...]]: the element carries the range
                (elem,) = typing.get_args(arg)
                numeric = numeric or typing.get_origin(elem) is typing.Annotated or elem in (int, float)
                metas.append(getattr(elem, "__metadata__", ()))
            elif arg in (int, float):
                numeric = True
        if key == "controller.lqr.Q":  # a matrix, bounded by its own validator (WEIGHT_MAX)
            assert "1e+12" in refused(CONFIG, "controller.lqr.Q=[1e13, 1, 1, 1, 1]")
            continue
        if numeric and not all(_bounds([m for ms in metas for m in ms])):
            unbounded.append(key)
    assert unbounded == []


# At 20 Hz the shipped stick compensator's 20 Hz output filter is past Nyquist and would be the
# line refused first (issue 18 made stick the default); these rows check the other rate rules, so
# they run friction kind none. The stick rule's own line: test_the_stick_filters_must_be_below_nyquist.
NO_STICK = "controller.friction_compensation.kind=none"


@pytest.mark.parametrize("sets,needle", [
    (["limits.max_latency_ms=4"], "expected within [5, 250] ms at controller.rate_hz 200"),
    (["controller.rate_hz=1000", "limits.max_latency_ms=60"], "expected within [1, 50] ms"),
    (["controller.rate_hz=20", NO_STICK], "limits.max_latency_ms: got 25.0, expected within [50, 250] ms"),
    (["controller.rate_hz=20", "limits.max_latency_ms=100", "rig.max_step_s=1e-5", NO_STICK],
     "rig.max_step_s: got 1e-05, expected >= 5e-05 s"),
    (["limits.max_corrupt_frames=51"], "limits.max_corrupt_frames: got 51"),
    (["controller.rate_hz=20", "limits.max_latency_ms=100", "limits.max_corrupt_frames=6", NO_STICK],
     "limits.max_corrupt_frames: got 6, expected at most 5"),
    (["rig.initial_slider=0.3"], "rig.initial_slider: got 0.3"),
])
def test_rate_dependent_bounds(sets, needle):
    line = refused(CONFIG, *sets)
    assert needle in line, line


def test_the_stick_filters_must_be_below_nyquist():
    """The shipped stick compensator at a low rate: its own rule gives one line, in the loader and
    in check-config; the same rate with kind none passes that rule."""
    low = ("controller.rate_hz=20", "limits.max_latency_ms=100")
    line = refused(CONFIG, *low)
    assert "controller.friction_compensation.stick.output_cutoff_hz: got 20.0, expected below half " \
           "rate_hz (10 Hz)" in line, line
    line = refused(CONFIG, *low, "controller.friction_compensation.stick.output_cutoff_hz=5",
                   "controller.friction_compensation.stick.rate_cutoff_hz=12")
    assert "controller.friction_compensation.stick.rate_cutoff_hz: got 12.0, expected below half" in line
    one_line_exit_2(check(CONFIG, *low), "controller.friction_compensation.stick.output_cutoff_hz: got 20.0",
                    "expected below half rate_hz (10 Hz)")
    load_config(CONFIG, [*low, NO_STICK])
    load_config(CONFIG, [*low, "controller.friction_compensation.stick.output_cutoff_hz=5"])


def test_hil_latency_of_150_ms_at_200_hz_stays_valid():
    lc = load_config(ROOT / "config" / "hil.yaml")
    assert lc.config.limits.max_latency_ms == 150.0 and lc.config.controller.rate_hz == 200.0


@pytest.mark.slow
def test_an_inf_in_q_is_one_line_not_six(tmp_path):
    for q in ("[.inf, 1, 1, 1, 1]", "[[1,0,0,0,0],[0,1,0,0,0],[0,0,.inf,0,0],[0,0,0,1,0],[0,0,0,0,1]]"):
        path = tmp_path / "q.yaml"
        path.write_text(GOOD.replace("    Q: null", f"    Q: {q}"))
        one_line_exit_2(check(path), "controller.lqr.Q: got inf at [", "expected finite numbers")


# ---------------------------------------------------------------------- 5. stroke vs the slider pot
def test_the_stroke_limit_must_be_inside_the_slider_sensor_span():
    line = refused(CONFIG, "plant.stroke=4", "limits.stroke=1.0")
    assert "limits.stroke: got 1.0, expected inside the slider sensor's measurable span" in line
    assert "[-0.2475, 0.2475] m" in line
    line = refused(CONFIG, "sensors.slider.scale=0.02")  # +-0.099 m visible, the trip at 0.2
    assert "limits.stroke: got 0.2" in line and "sensors.slider" in line
    assert "plant.stroke/2" in refused(CONFIG, "limits.stroke=0.25")  # the end cap comes first
    load_config(CONFIG, ["limits.stroke=0.24"])  # inside both


@pytest.mark.slow
def test_the_stroke_limit_against_the_calibrated_zero(tmp_path):
    from pendctl.calibration import write_zeros
    from pendctl.control.sensors import Zeros

    sets = [f"sensors.calibration_file={tmp_path / 'zeros.yaml'}", *here(tmp_path)]
    lc = load_config(CONFIG, sets)
    write_zeros(lc, Zeros(slider=4.0, angle=0.0), 10, {"slider": 0.0, "angle": 0.0})
    line = one_line_exit_2(check(CONFIG, *sets), "limits.stroke: got 0.2", "calibrated zero 4 V")
    assert str(tmp_path / "zeros.yaml") in line


# ---------------------------------------------------------------------- 6. the daemon's paths
@pytest.mark.slow
def test_socket_paths(tmp_path):
    long_dir = tmp_path / ("d" * (107 - len(str(tmp_path))))
    long_dir.mkdir()
    (tmp_path / "file").write_text("")
    cases = [
        ('daemon.socket="/tmp/a\\0b.sock"', "a path with a NUL byte"),
        (f"daemon.socket={long_dir / 'pendctl.sock'}", "at most 107 bytes"),
        (f"daemon.socket={tmp_path / 'missing' / 'p.sock'}",
         "does not exist; the daemon creates only /run/pendctl"),
        (f"daemon.socket={tmp_path / 'file' / 'p.sock'}", "is not a folder"),
        (f"daemon.socket={tmp_path / 'file'}", "it exists and is not a socket"),
        ("daemon.socket=/sys/pendctl.sock", "a folder this user can write (/sys:"),
    ]
    for sets, needle in cases:
        line = one_line_exit_2(check(CONFIG, sets, f"daemon.flight_recorder_dir={tmp_path}"), needle)
        assert line.startswith("config error: --set: daemon.socket: got"), line


def test_the_default_runtime_folder_may_be_missing():
    lc = load_config(CONFIG, ["daemon.socket=/run/pendctl/pendctl.sock",
                              "daemon.flight_recorder_dir=/tmp"])
    if not os.path.isdir("/run/pendctl") and not os.access("/run", os.W_OK):
        with pytest.raises(ConfigError, match="the systemd unit's RuntimeDirectory makes it"):
            preflight(lc)
        return
    pf = preflight(lc)
    assert pf.socket == "/run/pendctl/pendctl.sock"
    assert not os.path.isdir("/run/pendctl") or pf.socket_note != "/run/pendctl will be created"


@pytest.mark.slow
def test_recorder_folders(tmp_path):
    (tmp_path / "file").write_text("")
    cases = [
        (f"daemon.flight_recorder_dir={tmp_path / 'file'}", "expected a folder (it is not one)"),
        (f"daemon.flight_recorder_dir={tmp_path / 'no' / 'such'}", "does not"),
        ("daemon.flight_recorder_dir=/sys", "a folder this user can write"),
        ("daemon.flight_recorder_dir=/sys/pendctl", "a folder this user can create (/sys:"),
        ('daemon.flight_recorder_dir="/tmp/a\\0b"', "NUL"),
    ]
    for sets, needle in cases:
        line = one_line_exit_2(check(CONFIG, sets, f"daemon.socket={tmp_path / 's.sock'}"), needle)
        assert line.startswith("config error: --set: daemon.flight_recorder_dir: got"), line
    lc = load_config(CONFIG, here(tmp_path))
    assert preflight(lc).recorder_note == "will be created at start" and not (tmp_path / "fr").exists()
    assert preflight(lc, create=True).recorder_note == "created" and (tmp_path / "fr").is_dir()
    assert preflight(lc).recorder_note == "writable"
    assert not list((tmp_path / "fr").iterdir())  # the write probe left nothing behind


# ---------------------------------------------------------------------- 7. check-config == start
def _answers(path: str) -> bool:
    import socket

    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        try:
            s.connect(path)
        except OSError:
            return False
    return True


def _start_outcome(tmp_path: Path, sets: list[str]) -> tuple[int, str]:
    """`pendctl start` with ``sets``: (rc, its one error line) if it refuses, (rc, '') once it ran."""
    sock = next((s.split("=", 1)[1] for s in sets if s.startswith("daemon.socket=")), "")
    args = [sys.executable, "-m", "pendctl", "start", "--config", str(CONFIG),
            *(a for s in sets for a in ("--set", s))]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        end = time.monotonic() + 30
        while p.poll() is None and time.monotonic() < end:
            if sock and _answers(sock):  # serving: past the checks, the signal handlers in place
                p.send_signal(signal.SIGTERM)
                break
            time.sleep(0.05)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    if p.returncode == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, err
        return 2, lines[0]
    assert "Traceback" not in err, err
    return p.returncode, ""


def _matrix(tmp: Path) -> list[tuple[str, list[str], bool]]:
    (tmp / "file").write_text("")
    fifo = tmp / "cal.fifo"
    os.mkfifo(fifo)
    return [
        ("fine", [], True),
        ("recorder folder created at start", [f"daemon.flight_recorder_dir={tmp / 'new'}"], True),
        ("socket in a missing folder", [f"daemon.socket={tmp / 'nope' / 's.sock'}"], False),
        ("socket path too long", [f"daemon.socket={tmp / ('s' * 120)}"], False),
        ("socket path with a NUL", ['daemon.socket="/tmp/x\\0y.sock"'], False),
        ("socket path is a file", [f"daemon.socket={tmp / 'file'}"], False),
        ("no such socket group", ["daemon.socket_group=no-such-group-pendctl"], False),
        ("recorder folder is a file", [f"daemon.flight_recorder_dir={tmp / 'file'}"], False),
        ("recorder folder not writable", ["daemon.flight_recorder_dir=/sys"], False),
        ("recorder folder's parent missing", [f"daemon.flight_recorder_dir={tmp / 'a' / 'b'}"], False),
        ("calibration file missing", [f"sensors.calibration_file={tmp / 'none.yaml'}"], False),
        ("calibration file is a FIFO", [f"sensors.calibration_file={fifo}"], False),
        ("stiff friction: too many sub-steps", ["plant.friction.stiffness=1e9", "controller.rate_hz=20",
                                                "limits.max_latency_ms=100"], False),
        ("telemetry ring too big", ["controller.rate_hz=2000", "daemon.flight_recorder_s=600"], False),
        ("LQR weights past the Riccati solver", ["controller.lqr.Q=[1e12,1e12,1e12,1e12,1e12]",
                                                 "controller.lqr.R=1e-12"], False),
        ("LQR weights that see no mode", ["controller.lqr.Q=[0,0,0,0,0]"], False),
        ("free run on a real-time rig", ["daemon.free_run=true"], False),
    ]


def _check_in_process(capsys, sets: list[str]) -> tuple[int, str]:
    """`pendctl check-config` as the CLI's main() runs it, in this process: (status, stderr).
    The subprocess path of check-config (python -m pendctl, its exit status, its stderr) is
    tested in tests/test_config_errors.py; here the 18 cases' 18 interpreter start-ups were
    half of this test's time."""
    from pendctl.cli.main import main

    capsys.readouterr()
    status = main(["check-config", "--config", str(CONFIG), *(a for s in sets for a in ("--set", s))])
    return status, capsys.readouterr().err


@pytest.mark.slow
def test_check_config_rejects_exactly_what_start_rejects(tmp_path, capsys):
    base = [f"daemon.socket={tmp_path / 'd.sock'}", f"daemon.flight_recorder_dir={tmp_path}",
            "daemon.realtime.enabled=false", "backend.kind=sim", "backend.sim.mode=realtime"]
    disagree = []
    for name, sets, ok in _matrix(tmp_path):
        keys = {s.split("=", 1)[0] for s in sets}
        all_sets = [b for b in base if b.split("=", 1)[0] not in keys] + sets
        c_rc, c_err = _check_in_process(capsys, all_sets)
        rc, line = _start_outcome(tmp_path, all_sets)
        c_line = c_err.strip()
        if ok:
            if not (c_rc == 0 and rc in (0, 128 + signal.SIGTERM)):
                disagree.append((name, c_rc, c_line, rc, line))
        elif not (c_rc == 2 and rc == 2 and c_line == line and "\n" not in c_line):
            disagree.append((name, c_rc, c_line, rc, line))
    assert disagree == []
    assert (tmp_path / "new").is_dir()  # start made the recorder's folder; check-config did not


@pytest.mark.slow
def test_simulate_runs_the_same_design_checks():
    r = pendctl("simulate", "--config", str(CONFIG), "--duration", "0.5",
                "--set", "controller.lqr.Q=[0,0,0,0,0]")
    one_line_exit_2(r, "the controller design failed", "controller.lqr.{Q, input_max}")
    r = pendctl("simulate", "--config", str(CONFIG), "--duration", "0.5", "--set", "controller.rate_hz=20",
                "--set", "limits.max_latency_ms=100", "--set", "plant.friction.stiffness=1e9",
                "--set", NO_STICK)  # the sub-step rule, not the stick filter's (refused first at 20 Hz)
    one_line_exit_2(r, "integration sub-steps")


@pytest.mark.slow
def test_design_failures_name_the_keys_and_print_no_warnings():
    r = check(CONFIG, "controller.lqr.state_max=[1e-9,1e-9,1e-9,1e-9,1e-9]", "controller.lqr.input_max=10")
    line = one_line_exit_2(r, "the controller design failed (", "Riccati")
    assert "plant.{m1, m2, L, J, g, b, A, tau, K}, controller.rate_hz, controller.lqr.{state_max, " \
           "input_max}" in line
    assert "Warning" not in r.stderr


# ---------------------------------------------------------------------- 8. small items
@pytest.mark.slow
def test_an_unknown_set_key_blames_set_with_a_did_you_mean():
    one_line_exit_2(check(CONFIG, "nosuch.key=1"), "config error: --set: nosuch: got an unknown key")
    line = one_line_exit_2(check(CONFIG, "valve.nul_voltage=5"), "config error: --set: valve.nul_voltage")
    assert "did you mean 'null_voltage'?" in line and "expected one of null_voltage, min_voltage" in line


@pytest.mark.slow
def test_an_unknown_file_key_says_unknown_key(tmp_path):
    path = tmp_path / "k.yaml"
    path.write_text(GOOD.replace("  tau: 0.12", "  tua: 0.12"))
    lines = [x for x in pendctl("check-config", "--config", str(path)).stderr.splitlines() if x]
    assert f"config error: {path}: plant.tua: got an unknown key, expected one of m1, m2, L, J, g, b, " \
           "A, tau, K, stroke, friction (did you mean 'tau'?)" in lines


def test_a_cross_key_rule_broken_by_set_says_so():
    line = refused(CONFIG, "valve.dac_bits=10")
    assert line.startswith(f"config error: {CONFIG} with --set valve.dac_bits: valve.null_voltage")


@pytest.mark.parametrize("content", [b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR",
                                     b"t_s,slider_m,angle_rad\n\xff\xfe,1\n"])
def test_plot_of_a_binary_file_is_one_line(tmp_path, content):
    path = tmp_path / "x.csv"
    path.write_bytes(content)
    line = one_line_exit_2(pendctl("plot", str(path), "-o", str(tmp_path / "x.png")), "binary data")
    assert "codec" not in line


def test_plot_of_a_fifo_does_not_block(tmp_path):
    fifo = tmp_path / "x.csv"
    os.mkfifo(fifo)
    one_line_exit_2(pendctl("plot", str(fifo), "-o", str(tmp_path / "x.png"), timeout=20),
                    "not a regular file")


def test_a_flick_after_the_end_of_the_run_is_one_line():
    r = pendctl("simulate", "--config", str(CONFIG), "--flick", "5:0.5", "--duration", "2")
    one_line_exit_2(r, "--flick 5:0.5", "before the end of the run (--duration 2 s)")


def test_config_comments_name_only_commands_that_exist():
    from pendctl.cli.main import build_parser

    parser = build_parser()
    commands = set(next(a for a in parser._actions if a.dest == "command").choices)
    for path in sorted((ROOT / "config").glob("*.yaml")):
        for name in re.findall(r"`pendctl ([a-z][a-z-]*)", path.read_text()):
            assert name in commands, f"{path.name} names `pendctl {name}`"


def test_pyproject_license_is_an_spdx_string():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["license"] == "MIT"
    floor = re.search(r"setuptools>=(\d+)", " ".join(meta["build-system"]["requires"]))
    assert floor and int(floor.group(1)) >= 77  # PEP 639 license expressions


def test_shipped_configs_pass_with_a_design_that_is_stable(tmp_path):
    for path in sorted((ROOT / "config").glob("*.yaml")):
        lc = load_config(path, [*here(tmp_path), "sensors.calibration_file=null", "daemon.socket_group=null"])
        pf = preflight(lc)
        assert pf.report.stable and math.isfinite(pf.null_v), path
