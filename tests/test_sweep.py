"""`pendctl sweep`: the fixed controller over grids and draws of simulated rigs.

Real runs throughout: the CLI in subprocesses (and in-process through its main()),
a real Dask LocalCluster on loopback, real signals, a real pty for the progress bar.
"""

from __future__ import annotations

import copy
import json
import math
import os
import pty
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from pendctl.cli.main import main
from pendctl.config import load_config
from pendctl.control.cycle import ControlCycle
from pendctl.simulate import simulate
from pendctl.study import space
from pendctl.study.cases import figures
from pendctl.study.table import read_csv
from tests.conftest import PLAIN

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "pendulum.yaml"
K = "rig.K"  # the rig's pressure gain (the truth; null: plant.K's)
TAU = "rig.tau"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def pendctl(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pendctl", *args], capture_output=True, text=True,
                          cwd=ROOT, env=ENV, timeout=timeout)


def small_sweep(tmp_path: Path, *extra: str) -> list[str]:
    return ["sweep", "--config", str(CONFIG), "--vary", f"{K}=x0.7:1.3:2", "--vary", f"{TAU}=0.1:0.2:2",
            "--flick", "1:0.5", "--duration", "4", "--out", str(tmp_path / "sweep.csv"), *extra]


# ---------------------------------------------------------------------- specs and spaces
def test_vary_specs_absolute_and_factors(cfg):
    v = space.resolve(space.parse_vary(f"{K}=x0.7:1.3:7"), cfg)
    assert v.relative and v.nominal == cfg.plant.K and v.n == 7
    assert v.absolute(0.7) == pytest.approx(0.7 * cfg.plant.K)
    assert v.label == f"{K} [x {cfg.plant.K:g}]"
    d = space.resolve(space.parse_vary(f"{TAU}=0.05:0.3:5"), cfg)
    assert not d.relative and d.absolute(0.05) == 0.05
    np.testing.assert_allclose(d.points(), [0.05, 0.1125, 0.175, 0.2375, 0.3])
    s = space.parse_vary(f"{K}=x0.5:2", samples=True)
    assert s.n is None and (s.start, s.stop) == (0.5, 2.0)
    seed = space.resolve(space.parse_vary("rig.seed=1:4:4"), cfg)
    assert seed.integer and seed.absolute(2.0) == 2 and isinstance(seed.absolute(2.0), int)


def test_grid_is_the_product_first_key_slowest(cfg):
    a = space.resolve(space.parse_vary(f"{K}=x0.5:1.5:3"), cfg)
    b = space.resolve(space.parse_vary(f"{TAU}=0.1:0.2:2"), cfg)
    cases = space.grid([a, b])
    assert [c.index for c in cases] == list(range(6))
    assert [c.coords for c in cases] == [(0.5, 0.1), (0.5, 0.2), (1.0, 0.1), (1.0, 0.2), (1.5, 0.1),
                                         (1.5, 0.2)]
    assert cases[4].values == (pytest.approx(1.5 * cfg.plant.K), 0.1)
    assert space.study_size([a, b], None) == 6


def test_samples_are_uniform_in_range_and_repeat_with_the_seed(cfg):
    a = space.resolve(space.parse_vary(f"{K}=x0.5:1.5", samples=True), cfg)
    b = space.resolve(space.parse_vary(f"{TAU}=0.1:0.2", samples=True), cfg)
    one, two = space.sample([a, b], 400, seed=7), space.sample([a, b], 400, seed=7)
    assert one == two
    assert one != space.sample([a, b], 400, seed=8)
    c = np.array([x.coords for x in one])
    assert (c[:, 0] >= 0.5).all() and (c[:, 0] < 1.5).all() and (c[:, 1] >= 0.1).all()
    assert abs(c[:, 0].mean() - 1.0) < 0.05 and abs(c[:, 1].mean() - 0.15) < 0.005  # uniform: 5 sigma
    assert [x.values[0] for x in one[:3]] == [pytest.approx(x * cfg.plant.K) for x in c[:3, 0]]


# ---------------------------------------------------------------------- a real sweep
@pytest.mark.slow
def test_small_sweep_writes_csv_and_json(tmp_path):
    r = pendctl(*small_sweep(tmp_path, "--metric", "settle_s", "--json", "--workers", "2"))
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""  # not a terminal: no progress bar
    s = json.loads(r.stdout)  # and nothing but the JSON on stdout
    assert s["cases"] == 4 and s["executor"] == "local" and s["workers"] == 2
    assert s["held"] + s["fell"] == 4 and s["simulated_s"] == pytest.approx(16.0)
    assert s["metric"]["name"] == "settle_s" and s["samples"] is None
    header, rows = read_csv(str(tmp_path / "sweep.csv"))
    assert header == ["case", K, f"{K}_factor", TAU, "fell", "tripped", "trip_reason", "trip_t_s",
                      "armed_at_s", "max_angle_deg", "max_slider_mm", "settle_s", "residual_deg",
                      "valve_std_v", "valve_hf_share", "engine"]
    assert [r[0] for r in rows] == ["0", "1", "2", "3"]
    assert [(float(r[2]), float(r[3])) for r in rows] == [(0.7, 0.1), (0.7, 0.2), (1.3, 0.1), (1.3, 0.2)]
    for row in rows:
        rec = dict(zip(header, row, strict=True))
        assert rec["fell"] == "0" and rec["trip_reason"] == ""
        assert 0 < float(rec["max_angle_deg"]) < 5 and 0 < float(rec["settle_s"]) < 2
        assert 0 < float(rec["residual_deg"]) < 0.5 and 0 < float(rec["valve_std_v"]) < 2


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


@pytest.mark.parametrize("study", ["grid", "samples"])
@pytest.mark.slow
def test_plot_writes_a_png_map(tmp_path, study):
    """A grid's heat map, and --samples N random draws' scatter (their CSV: N rows in range)."""
    pytest.importorskip("matplotlib", reason="--plot needs the plot extra (matplotlib)")
    png = tmp_path / "map.png"
    if study == "grid":
        args = small_sweep(tmp_path, "--plot", str(png), "--json")
    else:
        args = ["sweep", "--config", str(CONFIG), "--vary", f"{K}=x0.7:1.3", "--vary", f"{TAU}=0.1:0.2",
                "--samples", "5", "--seed", "3", "--duration", "3", "--out", str(tmp_path / "sweep.csv"),
                "--plot", str(png), "--json"]
    r = pendctl(*args)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    n = 4 if study == "grid" else 5
    assert s["cases"] == n and s["plot"] == str(png)
    header, rows = read_csv(str(tmp_path / "sweep.csv"))
    assert len(rows) == n
    if study == "samples":
        assert s["samples"] == 5 and s["seed"] == 3
        factors = [float(dict(zip(header, r, strict=True))[f"{K}_factor"]) for r in rows]
        taus = [float(dict(zip(header, r, strict=True))[TAU]) for r in rows]
        assert all(0.7 <= f < 1.3 for f in factors) and all(0.1 <= t < 0.2 for t in taus)
        assert len(set(factors)) == 5  # draws, not a grid
    width, height = _png_size(png)
    assert width > 300 and height > 300


def pendctl_without(modules: tuple[str, ...], *args: str) -> subprocess.CompletedProcess:
    """The CLI in a Python where importing ``modules`` fails, as where they are not installed."""
    code = (f"import sys; sys.modules.update(dict.fromkeys({list(modules)!r})); "
            "from pendctl.cli.main import main; sys.exit(main(sys.argv[1:]))")
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=ROOT,
                          env=ENV, timeout=120)


@pytest.mark.slow
def test_plot_without_matplotlib_is_refused_before_any_case_runs(tmp_path):
    r = pendctl_without(("matplotlib",), *small_sweep(tmp_path, "--plot", str(tmp_path / "m.png")))
    assert r.returncode == 2
    assert r.stderr.strip() == "pendctl sweep: --plot needs matplotlib: pip install 'pendctl[plot]'"
    assert list(tmp_path.iterdir()) == []  # no CSV either: refused before the first case


@pytest.mark.parametrize("engine", ["one", "batch"])
@pytest.mark.slow
def test_every_case_is_the_fixed_controller_through_the_one_path(tmp_path, engine):
    """A row is simulate() of the case's config with the base config's controller: not a redesign."""
    assert main(small_sweep(tmp_path, "--workers", "1", "--engine", engine)) == 0
    header, rows = read_csv(str(tmp_path / "sweep.csv"))
    base = load_config(CONFIG).config
    row = dict(zip(header, rows[3], strict=True))
    case = load_config(CONFIG, [f"{K}={row[K]}", f"{TAU}={row[TAU]}"]).config
    fixed = ControlCycle(base)
    assert fixed.report.K.tolist() == ControlCycle(case).report.K.tolist()  # rig.* leaves the design
    mine = figures(simulate(case, 4.0, [(1.0, 0.5)], cycle=fixed))
    assert float(row["max_angle_deg"]) == mine["max_angle_deg"]
    assert float(row["valve_std_v"]) == mine["valve_std_v"]
    assert float(row["settle_s"]) == mine["settle_s"]
    assert row["engine"] == "one"  # --engine batch too: 4 cases are too few to batch
    redesign = load_config(CONFIG, [f"plant.K={row[K]}", f"plant.tau={row[TAU]}"]).config
    redesigned = figures(simulate(redesign, 4.0, [(1.0, 0.5)]))  # the controller designed for this rig
    assert redesigned["max_angle_deg"] != mine["max_angle_deg"]


def _sets(*overrides: str) -> list[str]:
    return [arg for o in overrides for arg in ("--set", o)]


GRID_FLICK = (0.8, 0.6)


def grid_sweep(folder: Path, *extra: str, plain: bool = True) -> list[str]:
    """30 cases of 2 s: enough alike for the batch engine (MIN_GROUP), some falling. On the plain
    LQR (conftest.PLAIN) unless ``plain`` is false: the loop the batch engine mirrors; the
    shipped controller's stick compensator and governor run on the one path."""
    return ["sweep", "--config", str(CONFIG), *_sets(*(PLAIN if plain else ())),
            "--vary", f"{K}=x0.1:1.3:6", "--vary", "rig.delay_s=0:0.06:5",
            "--flick", f"{GRID_FLICK[0]}:{GRID_FLICK[1]}", "--duration", "2",
            "--out", str(folder / "sweep.csv"), *extra]


def _csv_without_engine(path: Path) -> list[list[str]]:
    header, rows = read_csv(str(path))
    return [header[:-1], *(r[:-1] for r in rows)]


@pytest.mark.slow
def test_a_local_cluster_gives_the_local_results_case_by_case(tmp_path):
    distributed = pytest.importorskip("distributed")
    local, dask, one = tmp_path / "local", tmp_path / "dask", tmp_path / "one"
    for d in (local, dask, one):
        d.mkdir()
    assert main(grid_sweep(local, "--workers", "2")) == 0
    assert main(grid_sweep(one, "--workers", "2", "--engine", "one")) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        r = pendctl(*grid_sweep(dask, "--scheduler", cluster.scheduler_address, "--json"))
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["executor"] == cluster.scheduler_address and s["workers"] == 2
    assert s["engines"] == {"batch": 30} and s["fell"] >= 3 and s["held"] >= 3, s
    assert (dask / "sweep.csv").read_text() == (local / "sweep.csv").read_text()
    # and the batch's figures are the one path's, to the last digit of the CSV
    assert _csv_without_engine(local / "sweep.csv") == _csv_without_engine(one / "sweep.csv")


# ---------------------------------------------------------------------- hostile input
HOSTILE = [
    ([f"{K}=x0.7:1.3:0"], "N is 0"),
    ([f"{K}=x0.7:1.3:1e9"], "is not a whole number"),
    ([f"{K}=x0.7:1.3:1000000000"], "expected at most 1000000"),
    ([f"{K}=x0.7:1.3:1000", f"{TAU}=0.1:0.3:1000"], "1000000 cases (1000 x 1000), expected at most 10000"),
    ([f"{K}=x0.7:1.3:2"], None),  # (the control row: passes)
    ([f"{K}=nan:1.3:3"], "START is nan"),
    ([f"{K}=1e5:inf:3"], "STOP is inf"),
    ([f"{K}=x1.3:0.7:3"], "START 1.3 > STOP 0.7"),
    ([f"{K}=x0.7:1.3:1"], "N is 1 but START"),
    ([f"{K}=x0.7:0.7:3"], "expected a range"),
    ([f"{K}=x0:1.3:3"], "expected factors > 0"),
    ([f"{K}=0.7:1.3"], "expected START:STOP:N"),
    ([f"{K}"], "expected KEY=START:STOP:N"),
    ([f"{K}=x0.7:1.3:3", f"{K}=x1:2:2"], "is varied twice"),
    (["rig.KK=1:2:2"], "unknown key 'KK' in rig (did you mean rig.K?)"),
    (["rig.friction=1:2:2"], "is a section"),
    (["rig.drive=1:2:2"], "is not numeric (it holds 'first_order')"),
    (["estimator.kind=1:2:2"], "is not a key of the simulated rig"),
    (["plant.K=1e5:2e5:2"], "the controller is fixed by the config"),
    (["controller.rate_hz=100:200:2"], "the controller is fixed by the config"),
    (["rig.delay_s=x0.5:2:2"], "rig.delay_s has nominal value 0.0: factors (x) need a non-zero nominal"),
    (["rig.spool_cutoff_hz=x0.5:2:2"], "has nominal value null"),
    ([f"{K}=0.7:1.3:3"], "case 0 of 3 (rig.K=0.7): config error: --set: rig.K: got 0.7, expected "),
    ([f"{K}=0.7:1.3:3"], "(a leading x makes the range factors of the nominal 110000: rig.K=x0.7:1.3:3)"),
    ([f"{TAU}=0.001:20:3"], "case 1 of 3 (rig.tau=10.0005): config error: --set: rig.tau: got "
                            "10.000499999999999, expected "),
    (["rig.delay_s=0:0.6:3"], "case 1 of 3 (rig.delay_s=0.3): config error: --set: rig.delay_s: got 0.3"),
]


@pytest.mark.parametrize(("varies", "needle"), HOSTILE)
def test_hostile_vary_specs_are_one_line_before_any_case_runs(tmp_path, capsys, varies, needle):
    args = ["sweep", "--config", str(CONFIG), "--duration", "0.5", "--out", str(tmp_path / "s.csv")]
    for v in varies:
        args += ["--vary", v]
    status = main(args)
    err = capsys.readouterr().err
    if needle is None:
        assert status == 0, err
        return
    assert status == 2
    assert len(err.strip().splitlines()) == 1 and needle in err, err
    assert not (tmp_path / "s.csv").exists()


HOSTILE_FLAGS = [
    (["--samples", "0"], "--samples: got 0"),
    (["--samples", "1000000000"], "--samples: got 1000000000"),
    (["--samples", "20000"], "20000 cases (--samples 20000), expected at most 10000"),
    (["--max-cases", "0"], "--max-cases: got 0"),
    (["--workers", "0"], "--workers: got 0"),
    (["--workers", "1000000000"], "--workers: got 1000000000"),
    (["--duration", "nan"], "--duration: got nan"),
    (["--duration", "0"], "--duration: got 0"),
    (["--duration", "1e9"], "--duration: got 1000000000.0"),
    (["--flick", "5:0.5"], "at 5 s, expected a time before the end"),
    (["--flick", "nope"], "--flick 'nope': expected T:DW"),
    (["--seed", "-1"], "--seed: got -1"),
    (["--scheduler", "http://127.0.0.1:8786"], "expected tcp://HOST:PORT"),
    (["--scheduler", "tcp://127.0.0.1"], "expected tcp://HOST:PORT"),
    (["--scheduler", "tcp://127.0.0.1:99999"], "expected tcp://HOST:PORT"),
    (["--scheduler", "tcp://127.0.0.1:8786", "--workers", "2"], "expected one of them"),
    (["--scheduler", "tcp://127.0.0.1:8786", "--connect-timeout", "inf"], "--connect-timeout: got inf"),
    (["--out", "/nonexistent/s.csv"], "no such folder"),
    (["--plot", "/nonexistent/m.png"], "no such folder"),
]


@pytest.mark.parametrize(("flags", "needle"), HOSTILE_FLAGS)
def test_hostile_flags_are_one_line_exit_2(tmp_path, capsys, flags, needle):
    samples = "--samples" in flags
    vary = f"{K}=x0.7:1.3" if samples else f"{K}=x0.7:1.3:2"
    args = ["sweep", "--config", str(CONFIG), "--vary", vary, "--duration", "2",
            "--out", str(tmp_path / "s.csv")]
    status = main([*args, *flags])
    err = capsys.readouterr().err
    assert status == 2
    assert len(err.strip().splitlines()) == 1 and needle in err, err


@pytest.mark.slow
def test_argparse_refusals_are_one_line_too():
    for bad in (["--samples", "1e9"], ["--metric", "nope"], ["--workers", "many"]):
        r = pendctl("sweep", "--config", str(CONFIG), "--vary", f"{K}=x0.7:1.3:2", "--out", "/tmp/x.csv",
                    *bad)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.slow
def test_too_many_panels_is_refused_before_running(tmp_path, capsys):
    args = ["sweep", "--config", str(CONFIG), "--vary", f"{K}=x0.7:1.3:2", "--vary", f"{TAU}=0.1:0.2:2",
            "--vary", "rig.b=10:100:7", "--vary", "rig.m2=0.05:0.07:7", "--duration", "0.5",
            "--out", str(tmp_path / "s.csv"), "--plot", str(tmp_path / "m.png")]
    assert main(args) == 2
    assert "49 panels" in capsys.readouterr().err


@pytest.mark.slow
def test_missing_dask_names_the_extra(tmp_path):
    r = pendctl_without(("distributed", "dask"), *small_sweep(tmp_path, "--scheduler", "tcp://127.0.0.1:8786"))
    assert r.returncode == 2
    assert r.stderr.strip() == ("pendctl sweep: --scheduler needs dask.distributed, which is not "
                                "installed: pip install 'pendctl[cluster]'")


@pytest.mark.slow
def test_unreachable_schedulers_fail_in_bounded_time(tmp_path):
    pytest.importorskip("distributed")
    with socket.socket() as closed:  # a port nobody listens on
        closed.bind(("127.0.0.1", 0))
        dead = closed.getsockname()[1]
    with socket.socket() as silent:  # a port that accepts and never speaks
        silent.bind(("127.0.0.1", 0))
        silent.listen(4)
        for port, needle in ((dead, "no Dask scheduler answered within 2 s"),
                             (silent.getsockname()[1], "does not speak Dask's protocol")):
            t0 = time.monotonic()
            r = pendctl(*small_sweep(tmp_path, "--scheduler", f"tcp://127.0.0.1:{port}",
                                     "--connect-timeout", "2"), timeout=120)
            took = time.monotonic() - t0
            assert r.returncode == 2 and needle in r.stderr, r.stderr
            assert len(r.stderr.strip().splitlines()) == 1, r.stderr
            assert took < 60  # imports and the design on a loaded machine, plus 2-3 s of waiting
    assert not (tmp_path / "sweep.csv").exists()


# ---------------------------------------------------------------------- interrupt and terminal
def _children(pid: int) -> set[int]:
    out: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        out.update(int(c) for c in text)
    return out


@pytest.mark.slow
def test_ctrl_c_stops_the_workers_and_writes_nothing(tmp_path):
    out = tmp_path / "sweep.csv"
    p = subprocess.Popen([sys.executable, "-m", "pendctl", "sweep", "--config", str(CONFIG),
                          "--vary", f"{K}=x0.7:1.3:40", "--duration", "30", "--workers", "2",
                          "--engine", "one",
                          "--out", str(out)], cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True,
                         # a pytest started in the background by a shell without job control
                         # has SIGINT ignored, and a child would inherit that: give it a terminal's
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    workers: set[int] = set()
    while time.monotonic() < deadline and len(workers) < 2:  # the pool is up
        time.sleep(0.2)
        workers = _children(p.pid) if p.poll() is None else set()
    assert len(workers) >= 2, "the worker pool never started"
    time.sleep(1.0)
    os.killpg(p.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
    _, stderr = p.communicate(timeout=60)
    assert p.returncode == 130
    assert stderr.strip().startswith("pendctl sweep: interrupted after ") and "nothing written" in stderr
    assert len(stderr.strip().splitlines()) == 1, stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []
    for w in workers:
        assert not Path(f"/proc/{w}").exists() or "Z" in Path(f"/proc/{w}/stat").read_text().split()[2]


@pytest.mark.slow
def test_an_interrupt_with_chunks_still_queued_leaves_no_thread_traceback(monkeypatch):
    """CI once printed "Exception in thread" above the one line: the pool's manager thread
    saw a worker die before the shutdown woke it, and marked an already-cancelled future
    broken. The shutdown is held back 0.5 s here, so the manager always sees the deaths
    first: the scheduling CI met by chance (and the old order failed every time)."""
    import multiprocessing
    import threading
    from concurrent.futures import ProcessPoolExecutor

    from pendctl.study.executors import chunked, run_local
    from pendctl.study.sweep import prepare

    plan = prepare(load_config(CONFIG), [f"{K}=x0.7:1.3:40"], duration=5.0, engine="one")
    assert len(chunked(plan.cases, 2, plan.study)) > 2 + 1  # beyond the pool's call queue
    thread_errors: list[str] = []
    monkeypatch.setattr(threading, "excepthook", lambda a: thread_errors.append(repr(a.exc_value)))
    shutdown = ProcessPoolExecutor.shutdown

    def late_shutdown(self, *args, **kwargs):
        time.sleep(0.5)
        return shutdown(self, *args, **kwargs)

    monkeypatch.setattr(ProcessPoolExecutor, "shutdown", late_shutdown)

    def ctrl_c(done: int) -> None:  # the first progress report, 0.25 s in: chunks are queued
        raise KeyboardInterrupt

    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        run_local(plan.study, plan.cases, 2, ctrl_c)
    assert thread_errors == []
    assert multiprocessing.active_children() == []
    assert time.monotonic() - t0 < 30  # stopped, not run to the end (40 cases of 5 s)


def test_ctrl_c_while_the_commands_load_is_exit_130_without_a_traceback(monkeypatch, capsys):
    """Found by Ctrl-C at random moments of a sweep: 1 of 15 landed while the command
    modules imported (before main()'s try) and printed a KeyboardInterrupt traceback."""
    from pendctl.cli import main as cli_main

    def importing(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli_main, "build_parser", importing)
    try:
        status = cli_main.main(["sweep", "--help"])
    except KeyboardInterrupt:  # uncaught, it would end the whole pytest session
        pytest.fail("main() let a KeyboardInterrupt out (a traceback on the terminal)")
    assert status == 130
    assert capsys.readouterr().err == ""


@pytest.mark.slow
def test_progress_bar_only_on_a_terminal(tmp_path):
    master, slave = pty.openpty()
    p = subprocess.Popen([sys.executable, "-m", "pendctl", *small_sweep(tmp_path, "--workers", "1")],
                         cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=slave, text=True)
    os.close(slave)
    seen = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # EIO: the child closed the pty
            break
        if not chunk:
            break
        seen += chunk
    p.wait(timeout=120)
    os.close(master)
    assert p.returncode == 0
    text = seen.decode()
    assert "sweep [" in text and "4/4 cases" in text, text


def test_figures_of_a_fallen_case():
    cfg = load_config(CONFIG, ["rig.K=2e4"]).config  # a weak valve: the pendulum falls
    r = simulate(cfg, 4.0, [(1.0, 1.5)], cycle=ControlCycle(load_config(CONFIG).config))
    f = figures(r)
    assert f["fell"] and f["tripped"] and f["trip_reason"] in ("angle", "stroke")
    assert f["residual_deg"] is None and f["valve_std_v"] is None
    assert math.isfinite(f["max_angle_deg"]) and f["trip_t_s"] > 1.0


# ---------------------------------------------------------------------- the batch path
def _batch_against_one_path(sets: list[str], varies: list[str], samples: int | None = None,
                            duration: float = 3.0, flicks=((1.0, 0.8),)) -> Counter:
    """Every case of the study through the batch and through simulate(): rows, trips, figures.

    The controller is the plain LQR (conftest.PLAIN, then ``sets``): what the batch mirrors.
    The shipped one (stick compensation, chatter governor) would send every case to the one
    path and compare the one path with itself (test_a_governed_or_stick_controller_runs_...)."""
    from pendctl.study.batch import simulate_batch
    from pendctl.study.cases import case_config
    from pendctl.study.sweep import prepare

    plan = prepare(load_config(CONFIG, [*PLAIN, *sets]), varies, samples=samples, seed=5,
                   duration=duration, flicks=list(flicks))
    results, why = simulate_batch(plan.study, plan.cases, record_all=True)
    seen: Counter = Counter()
    for case, r, note in zip(plan.cases, results, why, strict=True):
        assert r is not None, note
        one = simulate(case_config(plan.study, case), duration, list(flicks),
                       cycle=copy.deepcopy(plan.study.template))
        diff = float(np.max(np.abs(one.rows[:, :11] - r.rows[:, :11])))
        assert diff <= 1e-9, (case, diff)
        assert (one.trip is None) == (r.trip is None), case
        if one.trip:
            assert (one.trip["reason"], one.trip["t_s"]) == (r.trip["reason"], r.trip["t_s"])
        assert figures(one) == figures(r), case
        seen["fell" if figures(one)["fell"] else "held"] += 1
        seen["never_armed"] += figures(one)["armed_at_s"] is None
        if one.trip:
            seen[one.trip["reason"]] += 1
    return seen


@pytest.mark.slow
def test_batch_is_the_one_path_on_random_mismatched_rigs():
    seen = _batch_against_one_path(
        ["rig.friction.static=12"],
        ["rig.K=x0.1:1.5", "rig.tau=0.06:0.3", "rig.m2=0.03:0.1", "rig.L=0.12:0.25", "rig.delay_s=0:0.05",
         "rig.seed=0:5", "rig.friction.coulomb=0:8"], samples=30)
    assert seen["held"] >= 5 and seen["fell"] >= 5, seen  # both kinds of case, not a vacuous test
    assert seen["angle"] + seen["stroke"] >= 5, seen


@pytest.mark.slow
def test_batch_is_the_one_path_with_spool_lag_and_whole_period_delays():
    seen = _batch_against_one_path([], ["rig.delay_s=0:0.02:5", "rig.spool_cutoff_hz=8:100:3",
                                        "rig.K=x0.8:1.2:2"])  # 5 ms steps: exactly 0-4 periods
    assert seen["held"] + seen["fell"] == 30


@pytest.mark.slow
def test_batch_is_the_one_path_with_the_other_estimator_and_wrong_sensors():
    seen = _batch_against_one_path(
        ["controller.rate_hz=1000", "estimator.kind=filtered_derivative", "estimator.lowpass_hz=40",
         "rig.friction.model=none", "rig.sensors.angle.offset=0.02", "rig.sensors.slider.scale=0.052"],
        ["rig.K=x0.6:1.4", "rig.delay_s=0:0.01", "rig.b=30:100"], samples=8, duration=2.5)
    assert seen["held"] + seen["fell"] == 8


@pytest.mark.slow
def test_batch_is_the_one_path_with_the_feedback_bounded():
    varies = ["rig.K=x0.6:1.4:3", "rig.delay_s=0:0.04:3", "rig.friction.coulomb=0:10:3"]
    seen = _batch_against_one_path(["controller.output_limit=1.5", "rig.friction.static=15"], varies,
                                   flicks=((1.0, 1.0),))
    assert seen["held"] >= 3 and seen["fell"] >= 3, seen  # the bound binds: some cases lose it


@pytest.mark.slow
def test_batch_is_the_one_path_through_pressure_and_rail_trips():
    seen = _batch_against_one_path([], ["rig.chamber_mean_pressure=0:8.2e5:5",
                                        "rig.sensors.angle.offset=0:4.97:3"], flicks=((0.7, 0.6),))
    # a pressure rail trips (mean 0: chamber B below the transducer's live zero), a mean above
    # limits.pressure_max trips on pressure, an angle pot past its rail in IDLE never arms
    assert seen["pressure"] >= 2 and seen["sensor_rail"] >= 1 and seen["never_armed"] >= 3, seen


@pytest.mark.slow
def test_the_pneumatic_drive_runs_on_the_one_path_and_says_so(tmp_path):
    r = pendctl("sweep", "--config", str(CONFIG), "--set", "rig.drive=pneumatic", "--vary",
                "rig.delay_s=0:0.01:2", "--duration", "1", "--out", str(tmp_path / "s.csv"), "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["engines"] == {"one": 2}
    assert "first-order drive only" in next(iter(s["one_path_because"]))


@pytest.mark.parametrize("kind", ["coulomb", "dither", "knocker"])
@pytest.mark.slow
def test_a_friction_compensator_runs_on_the_one_path_and_says_so(tmp_path, kind):
    r = pendctl("sweep", "--config", str(CONFIG), "--set", f"controller.friction_compensation.kind={kind}",
                "--vary", "rig.delay_s=0:0.01:2", "--duration", "1", "--out", str(tmp_path / "s.csv"),
                "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["engines"] == {"one": 2}
    assert f"friction_compensation.kind {kind}" in next(iter(s["one_path_because"]))


STICK_WHY = "controller.friction_compensation.kind stick: the batch path mirrors plain state feedback only"
GOVERNOR_WHY = "controller.governor.enabled: the batch path mirrors an ungoverned bound only"


@pytest.mark.parametrize(("sets", "because"), [
    ((), STICK_WHY),  # the shipped controller: both; the compensator is named first
    (("controller.governor.enabled=false",), STICK_WHY),
    (("controller.friction_compensation.kind=none",), GOVERNOR_WHY),
])
def test_a_governed_or_stick_controller_runs_on_the_one_path_with_its_reason(sets, because):
    """The batch mirrors neither the stick compensator nor the chatter governor: each alone sends
    every case to the one path (simulate_batch gives None and the reason), as the CLI reports."""
    from pendctl.study.batch import simulate_batch
    from pendctl.study.sweep import prepare

    def batch(*overrides: str):
        plan = prepare(load_config(CONFIG, list(overrides)), ["rig.delay_s=0:0.01:3"], duration=0.5)
        return simulate_batch(plan.study, plan.cases)

    results, why = batch(*sets)
    assert results == [None] * 3 and why == [because] * 3
    results, why = batch(*PLAIN)  # the control: the plain loop is batched
    assert None not in results and why == [""] * 3


def test_a_sweep_of_the_shipped_controller_is_separate_one_path_runs(tmp_path, capsys):
    """The grid of the batch-equality test above on the shipped config: every case on the one
    path with the reason in the summary, and every CSV row is simulate() of that case's config
    with the base config's controller, run here on its own, to the last digit."""
    from pendctl.study.table import _cell

    assert main(grid_sweep(tmp_path, "--workers", "2", "--json", plain=False)) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["engines"] == {"one": 30} and s["one_path_because"] == {STICK_WHY: 30}, s
    assert s["fell"] >= 3 and s["held"] >= 3, s  # both kinds of case
    header, rows = read_csv(str(tmp_path / "sweep.csv"))
    fixed = ControlCycle(load_config(CONFIG).config)
    for row in rows:
        rec = dict(zip(header, row, strict=True))
        case = load_config(CONFIG, [f"{K}={rec[K]}", f"rig.delay_s={rec['rig.delay_s']}"]).config
        mine = figures(simulate(case, 2.0, [GRID_FLICK], cycle=copy.deepcopy(fixed)))
        assert {k: rec[k] for k in mine} == {k: _cell(v) for k, v in mine.items()}, rec["case"]
        assert rec["engine"] == "one"


def test_a_run_calm_only_in_its_last_second_is_measured_as_never_calm():
    """SimResult.steady_window has none (under 1 s left after 'settling'); the sweep's figures
    take the second half after the flick, as for a run that never calms."""
    from pendctl.simulate import SimResult
    from pendctl.telemetry import COLUMNS

    period, n = 0.005, 4000  # 20 s
    rows = np.zeros((n, len(COLUMNS)))
    t = np.arange(n) * period
    rows[:, COLUMNS.index("t_s")] = t
    angle = np.radians(0.6) * np.sin(2 * np.pi * 1.5 * t)  # hovering above the 0.5 deg threshold
    angle[t > 19.6] = 0.0  # "calm" for the last 0.4 s
    rows[:, COLUMNS.index("angle_rad")] = angle
    rows[:, COLUMNS.index("valve_v")] = 5.0 + np.sin(2 * np.pi * 8.0 * t)  # 8 Hz: chatter
    rows[:, COLUMNS.index("state")] = 1  # RUNNING throughout
    r = SimResult(rows=rows, flicks=[(2.0, 0.5)], trip=None, wall_s=1.0, duration_s=20.0,
                  limits=(0.2, 0.35), extra={"armed_at_s": 0.0})
    assert r.steady_window() is None and 17.0 < r.settle_s() < 18.0  # calm after t = 19.5 s
    f = figures(r)
    assert f["residual_deg"] == pytest.approx(0.6, rel=1e-3)
    sel = t >= 11.0 - 1e-9
    assert f["valve_std_v"] == pytest.approx(float(rows[sel, COLUMNS.index("valve_v")].std()))
    assert f["valve_hf_share"] > 0.99


@pytest.mark.slow
def test_batch_tasks_are_sized_by_the_memory_their_histories_take():
    from pendctl.study.batch import MIN_GROUP
    from pendctl.study.executors import MAX_BATCH, MAX_BATCH_BYTES, batch_cap, chunked
    from pendctl.study.sweep import prepare

    lc = load_config(CONFIG, ["controller.rate_hz=1000"])
    short = prepare(lc, [f"{K}=x0.7:1.3:100"], duration=12.0)
    assert batch_cap(short.study) == MAX_BATCH
    assert [len(c) for c in chunked(short.cases, 2, short.study)] == [50, 50]  # one per worker
    long = prepare(lc, [f"{K}=x0.7:1.3:100"], duration=600.0)
    assert batch_cap(long.study) * 32 * 600_000 <= MAX_BATCH_BYTES
    assert batch_cap(long.study) < MIN_GROUP  # too long to batch: one-path tasks, several a worker
    assert max(len(c) for c in chunked(long.cases, 2, long.study)) <= 13
