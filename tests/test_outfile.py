"""Output files appear whole or not at all (pendctl.outfile), on a real filesystem.

Found by Ctrl-C at random moments: `simulate --out` wrote its CSV in place, so an interrupt
while writing left a short file that `identify` and `plot` would read as a short run.
"""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from pendctl import telemetry
from pendctl.outfile import replacing, save_figure, write_text
from tests.conftest import CONFIG

ROOT = Path(__file__).resolve().parent.parent


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp" in p.name)


def test_a_new_file_is_whole_with_the_umask_mode(tmp_path):
    old = os.umask(0o027)
    try:
        write_text(tmp_path / "zeros.yaml", "a: 1\n")
    finally:
        os.umask(old)
    p = tmp_path / "zeros.yaml"
    assert p.read_text() == "a: 1\n"
    assert stat.S_IMODE(p.stat().st_mode) == 0o640
    assert leftovers(tmp_path) == []


def test_a_replaced_file_keeps_its_mode(tmp_path):
    p = tmp_path / "run.csv"
    p.write_text("old\n")
    p.chmod(0o604)
    write_text(p, "new\n")
    assert p.read_text() == "new\n" and stat.S_IMODE(p.stat().st_mode) == 0o604


@pytest.mark.parametrize("error", [KeyboardInterrupt, OSError])
def test_an_interrupted_write_leaves_the_old_file_and_no_temporary(tmp_path, error):
    p = tmp_path / "run.csv"
    p.write_text("the old run\n")
    with pytest.raises(error), replacing(p) as tmp:
        Path(tmp).write_text("half a ne")
        raise error()
    assert p.read_text() == "the old run\n"
    assert leftovers(tmp_path) == []


def test_an_interrupted_new_file_is_no_file(tmp_path):
    with pytest.raises(KeyboardInterrupt), replacing(tmp_path / "new.csv") as tmp:
        Path(tmp).write_text("half")
        raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_a_symlink_stays_and_its_file_is_replaced(tmp_path):
    real = tmp_path / "data" / "run.csv"
    real.parent.mkdir()
    real.write_text("old\n")
    link = tmp_path / "latest.csv"
    link.symlink_to(real)
    write_text(link, "new\n")
    assert link.is_symlink() and real.read_text() == "new\n"
    assert leftovers(real.parent) == [] and leftovers(tmp_path) == []


def test_a_fifo_is_written_in_place(tmp_path):
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    got: list[str] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()))
    reader.start()
    write_text(fifo, "through the pipe\n")
    reader.join(10)
    assert got == ["through the pipe\n"]
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and leftovers(tmp_path) == []


def test_the_csv_writer_interrupted_part_way_leaves_the_old_recording(tmp_path, monkeypatch):
    p = tmp_path / "run.csv"
    rows = np.zeros((5, len(telemetry.COLUMNS)))
    telemetry.write_csv(p, rows)
    before = p.read_bytes()

    def interrupted(rows):  # Ctrl-C while the rows are formatted and written
        raise KeyboardInterrupt

    monkeypatch.setattr(telemetry, "format_rows", interrupted)
    with pytest.raises(KeyboardInterrupt):
        telemetry.write_csv(p, np.ones((50, len(telemetry.COLUMNS))))
    assert p.read_bytes() == before and leftovers(tmp_path) == []


@pytest.mark.parametrize("name", ["plot.png", "plot.svg"])
@pytest.mark.slow
def test_a_figure_is_written_in_the_format_its_name_says(tmp_path, name):
    from pendctl.plotting import pyplot

    plt = pyplot()
    fig = plt.figure()
    fig.gca().plot([0, 1], [1, 0])
    save_figure(fig, tmp_path / name)
    plt.close(fig)
    head = (tmp_path / name).read_bytes()[:200]
    assert head.startswith(b"\x89PNG") if name.endswith(".png") else b"<svg" in head or b"<?xml" in head
    assert leftovers(tmp_path) == []


@pytest.mark.slow
def test_simulate_out_on_an_existing_file_replaces_it_whole(tmp_path):
    out = tmp_path / "sim.csv"
    out.write_text("an older run\n")
    subprocess.run([sys.executable, "-m", "pendctl", "simulate", "--config", str(CONFIG),
                    "--duration", "2", "--out", str(out)], cwd=ROOT, check=True,
                   capture_output=True, timeout=120)
    data = telemetry.read_csv(out)
    assert data["t_s"][-1] >= 1.99 and leftovers(tmp_path) == []


@pytest.mark.parametrize("flag, target, words", [
    ("--out", "/dev/full", "No space left on device"),  # a device: written in place, and full
    ("--out", "/proc/sim.csv", "No such file or directory"),  # a folder no file can be made in
    ("--plot", "/proc/sim.png", "No such file or directory"),
])
def test_an_output_that_cannot_be_written_is_one_line_exit_2(capsys, flag, target, words):
    from pendctl.cli.main import main

    if not os.path.exists(os.path.dirname(target)) or (target.startswith("/dev/")
                                                        and not os.path.exists(target)):
        pytest.skip(f"{target} is not on this machine")
    assert main(["simulate", "--config", str(CONFIG), "--duration", "0.5", flag, target]) == 2
    err = capsys.readouterr().err
    assert err == f"pendctl: {target}: {words}\n"
