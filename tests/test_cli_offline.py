"""`pendctl simulate` and `pendctl plot` as a user runs them: real processes, real files."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from tests.conftest import CONFIG


def pendctl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pendctl", *args], capture_output=True, text=True,
                          timeout=120)


@pytest.mark.slow
def test_simulate_writes_csv_plot_and_json(tmp_path):
    out, png = tmp_path / "run.csv", tmp_path / "run.png"
    r = pendctl("simulate", "--config", str(CONFIG), "--duration", "8", "--flick", "2:0.5",
                "--out", str(out), "--plot", str(png), "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    for key in ("max_angle_deg", "max_slider_m", "settle_s", "fell", "realtime_factor"):
        assert key in s
    assert s["fell"] is False and s["settle_s"] is not None and s["realtime_factor"] > 1
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8 * 200  # one row per control period
    for col in ("t_s", "slider_m", "angle_rad", "dp_pa", "valve_v"):
        assert col in rows[0]
    assert float(rows[1]["t_s"]) - float(rows[0]["t_s"]) == pytest.approx(0.005)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # pendctl plot reads the same CSV back
    png2 = tmp_path / "again.png"
    r = pendctl("plot", str(out), "-o", str(png2))
    assert r.returncode == 0, r.stderr
    assert png2.stat().st_size > 10_000


@pytest.mark.slow
def test_simulate_text_summary_is_one_readable_line():
    r = pendctl("simulate", "--config", str(CONFIG), "--duration", "3", "--flick", "1:0.3")
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("\n") == 1 and "held" in r.stdout and "calm after" in r.stdout


@pytest.mark.parametrize("args,needle", [
    (["--flick", "2"], "--flick"),
    (["--flick", "a:b"], "--flick"),
    (["--flick", "-1:0.5"], "--flick"),
    (["--duration", "0"], "--duration"),
    (["--duration", "nan"], "--duration"),
    (["--out", "/nonexistent-dir/x.csv"], "--out"),
    (["--duration", "ten"], "--duration"),
])
@pytest.mark.slow
def test_simulate_user_errors_are_one_line(args, needle):
    r = pendctl("simulate", "--config", str(CONFIG), *args)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and needle in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_plot_of_a_missing_or_foreign_file(tmp_path):
    r = pendctl("plot", str(tmp_path / "nope.csv"), "-o", str(tmp_path / "x.png"))
    assert r.returncode == 2 and "no such file" in r.stderr
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    r = pendctl("plot", str(bad), "-o", str(tmp_path / "x.png"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "missing column" in r.stderr
