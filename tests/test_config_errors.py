"""Bad configs: each problem is one line naming the key, exit status 2, no traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pendctl.config import load_config
from pendctl.errors import ConfigError
from tests.conftest import CONFIG

GOOD = CONFIG.read_text()


def run_check(path: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pendctl", "check-config", "--config", str(path), *extra],
                          capture_output=True, text=True, timeout=60)


def replaced(old: str, new: str) -> str:
    assert old in GOOD, old
    return GOOD.replace(old, new, 1)


# (name, config text, key path the error must name)
BAD_TEXTS = [
    ("unknown key", replaced("  m2: 0.06", "  m2: 0.06\n  mass_typo: 1"), "plant.mass_typo"),
    ("unknown section", GOOD + "\nextras:\n  a: 1\n", "extras"),
    ("wrong type string", replaced("  m1: 1.5 ", '  m1: "heavy" '), "plant.m1"),
    ("number as string", replaced("  m1: 1.5 ", '  m1: "1.5" '), "plant.m1"),
    ("bool as number", replaced("  m1: 1.5 ", "  m1: true "), "plant.m1"),
    ("missing required",
     replaced("  m1: 1.5          # slider (piston + carriage) mass [kg]\n", ""), "plant.m1"),
    ("negative mass", replaced("  m2: 0.06", "  m2: -0.06"), "plant.m2"),
    ("zero length", replaced("  L: 0.18", "  L: 0"), "plant.L"),
    ("nan", replaced("  b: 65.0", "  b: .nan"), "plant.b"),
    ("inf", replaced("  tau: 0.12", "  tau: .inf"), "plant.tau"),
    ("rate zero", replaced("  rate_hz: 200.0", "  rate_hz: 0"), "controller.rate_hz"),
    ("null outside range", replaced("  null_voltage: 5.0", "  null_voltage: 11.0"), "valve.null_voltage"),
    ("min above max", replaced("  min_voltage: 0.0", "  min_voltage: 10.5"), "valve.min_voltage"),
    ("limits wider than stroke", replaced("  stroke: 0.2 ", "  stroke: 0.3 "), "limits.stroke"),
    ("Q not PSD", replaced("    Q: null", "    Q: [1, -1, 1, 1, 1]"), "controller.lqr.Q"),
    ("Q wrong shape", replaced("    Q: null", "    Q: [1, 1, 1]"), "controller.lqr.Q"),
    ("R zero", replaced("    R: null", "    R: 0"), "controller.lqr.R"),
    ("R negative", replaced("    R: null", "    R: -1"), "controller.lqr.R"),
    ("gain wrong length", replaced("  gain: null", "  gain: [1, 2, 3]"), "controller.gain"),
    ("bad enum", replaced("  kind: lqr ", "  kind: mpc "), "controller.kind"),
    ("static below coulomb", replaced("    static: 4.5", "    static: 1.0"), "plant.friction.static"),
    ("angle limit past 90 deg", replaced("  angle: 0.35", "  angle: 2.0"), "limits.angle"),
    ("arm window past limit", replaced("  arm_angle: 0.03", "  arm_angle: 0.5"), "limits.arm_angle"),
    ("channel reused", replaced("    channel: 1\n", "    channel: 0\n"), "sensors.angle.channel"),
    ("channel out of range", replaced("    channel: 1\n", "    channel: 16\n"), "sensors.angle.channel"),
    ("zero scale", replaced("    scale: 0.05 ", "    scale: 0 "), "sensors.slider.scale"),
    ("section is a list", replaced("valve:\n", "valve: [1, 2]\nold_valve:\n"), "valve"),
    ("negative latency", replaced("  max_latency_ms: 25.0", "  max_latency_ms: -1"), "limits.max_latency_ms"),
    ("bad backend", replaced("  kind: sim ", "  kind: comedi "), "backend.kind"),
]


@pytest.mark.parametrize("name,text,key", BAD_TEXTS, ids=[b[0] for b in BAD_TEXTS])
def test_bad_config_is_one_line_naming_the_key(tmp_path, name, text, key):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    lines = err.value.lines
    assert any(f": {key}: " in line or f": {key}." in line for line in lines), lines
    for line in lines:
        assert line.startswith(f"config error: {path}: ")
        assert ("got" in line and "expected" in line) or "got" in line, line
        assert "\n" not in line


@pytest.mark.parametrize("name,text,key", BAD_TEXTS[:6], ids=[b[0] for b in BAD_TEXTS[:6]])
@pytest.mark.slow
def test_cli_bad_config_exit_2_no_traceback(tmp_path, name, text, key):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    out = run_check(path)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert out.stderr.count("\n") == 1, out.stderr
    assert key in out.stderr and out.stdout == ""


@pytest.mark.parametrize("content,needle", [
    ("", "empty file"),
    ("- 1\n- 2\n", "got a list"),
    ("plant: {m1: 1.5\n", "line"),
    ("plant:\n  m1: 1\n m2: 3\n", "line"),
    ("just a string", "got a str"),
    # values YAML cannot build: a ValueError inside PyYAML, a reader error, an unsafe tag
    ("plant: 2024-13-45\n", "cannot read this value (month must be in 1..12)"),
    ("plant: \x00\n", "special characters are not allowed"),
    ("plant: !!python/object:os.system x\n", "could not determine a constructor"),
])
@pytest.mark.slow
def test_file_level_problems_are_one_line(tmp_path, content, needle):
    path = tmp_path / "x.yaml"
    path.write_text(content)
    out = run_check(path)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.count("\n") == 1 and needle in out.stderr, out.stderr


@pytest.mark.slow
def test_missing_file_and_directory(tmp_path):
    for path, needle in ((tmp_path / "nope.yaml", "no such file"), (tmp_path, "is a directory")):
        out = run_check(path)
        assert out.returncode == 2 and needle in out.stderr and "Traceback" not in out.stderr


@pytest.mark.slow
def test_set_override_is_validated_and_named():
    out = run_check(CONFIG, "--set", "plant.m1=-3")
    assert out.returncode == 2
    assert out.stderr.strip() == "config error: --set: plant.m1: got -3, expected a value in [0.01, 100]"


def test_set_override_parses_yaml_lists():
    lc = load_config(CONFIG, ["controller.gain=[1,2,3,4,5]", "controller.rate_hz=500"])
    assert lc.config.controller.gain == [1, 2, 3, 4, 5]
    assert lc.config.controller.rate_hz == 500


@pytest.mark.parametrize("bad", ["plant.m1", "=3", "plant..m1=3", "plant.m1.x=3"])
@pytest.mark.slow
def test_malformed_set_is_one_line(bad):
    out = run_check(CONFIG, "--set", bad)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.count("\n") == 1, out.stderr


@pytest.mark.slow
def test_wrong_flag_is_one_line_exit_2():
    out = subprocess.run([sys.executable, "-m", "pendctl", "simulate", "--config", str(CONFIG), "--bogus"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "--bogus" in out.stderr


@pytest.mark.slow
def test_good_config_summary():
    out = run_check(CONFIG)
    assert out.returncode == 0, out.stderr
    assert "config ok" in out.stdout and "200 Hz" in out.stdout


def test_yaml_exponents_without_a_dot_are_numbers(tmp_path):
    path = tmp_path / "e.yaml"
    path.write_text(replaced("  K: 1.1e5 ", "  K: 11e4 "))
    assert load_config(path).config.plant.K == 1.1e5


@pytest.mark.parametrize("name", ["pendulum.yaml", "long-pendulum.yaml", "lab.yaml", "bridge.yaml",
                                  "hil.yaml"])
@pytest.mark.slow
def test_shipped_configs_validate(tmp_path, name):
    out = run_check(CONFIG.parent / name, "--no-host-checks")
    assert out.returncode == 0, out.stderr
    assert "not checked (--no-host-checks)" in out.stdout
    # and with this machine checked too, the paths moved where this user can write them
    out = run_check(CONFIG.parent / name, "--set", f"daemon.socket={tmp_path / 'd.sock'}",
                    "--set", f"daemon.flight_recorder_dir={tmp_path / 'fr'}",
                    "--set", "sensors.calibration_file=null", "--set", "daemon.socket_group=null")
    assert out.returncode == 0, out.stderr
    assert f"flight recorder {tmp_path / 'fr'} (will be created at start)" in out.stdout
    assert not (tmp_path / "fr").exists()  # check-config creates nothing
