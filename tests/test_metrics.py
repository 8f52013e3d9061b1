"""daemon.metrics: the Prometheus endpoint of a real daemon subprocess, read with urllib, served
by its exporter process (pendctl.daemon.exporter); that process' life beside the daemon's (its
scheduling, a SIGKILL of either, a stall); the Grafana dashboard checked against what it exports."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from pendctl.config.daemon import DaemonConfig
from pendctl.daemon.exporter import STALE_S
from pendctl.daemon.metrics import BUCKETS, MAX_RESTARTS
from tests.daemon_helpers import CONFIG, RELAXED, ROOT, DaemonProc, one_line_exit_2, pendctl

prometheus = pytest.importorskip("prometheus_client", reason="pip install 'pendctl[metrics]'")
from prometheus_client.parser import text_string_to_metric_families  # noqa: E402

DASHBOARD = ROOT / "contrib" / "grafana" / "pendctl.json"
FALL = ("limits.stroke=0.06",)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scrape(port: int) -> dict[str, list]:
    """Families by name -> their samples, from a real HTTP GET."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as r:
        assert r.status == 200
        assert r.headers["Content-Type"].startswith("text/plain")
        text = r.read().decode()
    return {f.name: f.samples for f in text_string_to_metric_families(text)} | {"_text": text}  # type: ignore[dict-item]


def value(fams: dict, sample: str, **labels: str) -> float | None:
    for fam in fams.values():
        if isinstance(fam, str):
            continue
        for s in fam:
            if s.name == sample and all(s.labels.get(k) == v for k, v in labels.items()):
                return s.value
    return None


CPUS = sorted(os.sched_getaffinity(0))
# the loop pinned to the last CPU where there are two: the exporter must keep off it
PIN = (f"daemon.realtime.cpu={CPUS[-1]}",) if len(CPUS) >= 2 else ()


def metrics_daemon(tmp: Path, port: int, *sets: str) -> DaemonProc:
    return DaemonProc(tmp, *RELAXED, *FALL, "daemon.metrics.enabled=true",
                      f"daemon.metrics.listen=127.0.0.1:{port}", *sets)


def exporter_of(d: DaemonProc, timeout: float = 30.0, other_than: int | None = None) -> int:
    """The pid of the daemon's exporter once it is up (a new one, with ``other_than``)."""
    end = time.monotonic() + timeout
    m: dict = {}
    while time.monotonic() < end:
        m = d.status()["metrics"]
        if m["state"] == "up" and m["pid"] not in (None, other_than):
            return m["pid"]
        time.sleep(0.05)
    raise AssertionError(f"no exporter up after {timeout} s: {m}; {d.stderr()[-1500:]}")


def gone(pid: int, timeout: float = 10.0) -> bool:
    """The process ended (no such pid, or a zombie nobody has reaped yet)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                return True
        except (FileNotFoundError, ProcessLookupError):
            return True
        time.sleep(0.05)
    return False


def proc_status(pid: int, key: str) -> str:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return line.split(":", 1)[1].strip()
    raise KeyError(key)


def refused(port: int, timeout: float = 5.0) -> bool:
    """Nothing listens on the port, within a bound: a killed process's leader shows as a zombie
    while its other threads (the HTTP one, holding the listening socket) are still exiting."""
    end = time.monotonic() + timeout
    while True:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) != 0:
                return True
        if time.monotonic() > end:
            return False
        time.sleep(0.05)


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    port = free_port()
    with metrics_daemon(tmp_path_factory.mktemp("metrics"), port, *PIN) as d:
        d.wait_socket()
        d.wait_state("RUNNING")
        yield d, port


@pytest.mark.slow
def test_the_histograms_have_the_buckets_from_10_us_to_100_ms(served):
    _, port = served
    fams = scrape(port)
    for name in ("pendctl_loop_wake_latency_seconds", "pendctl_loop_compute_seconds"):
        buckets = [s for s in fams[name] if s.name == f"{name}_bucket"]
        bounds = [float(s.labels["le"]) for s in buckets]
        assert bounds == [*BUCKETS, float("inf")], bounds
        assert bounds[0] == 10e-6 and bounds[-2] == 100e-3
        counts = [s.value for s in buckets]
        assert counts == sorted(counts) and counts[-1] > 0  # cumulative, and fed
        assert value(fams, f"{name}_count") == counts[-1]
        assert value(fams, f"{name}_sum") > 0
    assert 10e-6 < value(fams, "pendctl_loop_compute_seconds_sum") / value(
        fams, "pendctl_loop_compute_seconds_count") < 5e-3  # a mean compute in seconds, not us


def test_state_gauges_info_and_the_loop_counters(served):
    d, port = served
    a = scrape(port)
    time.sleep(0.5)
    b = scrape(port)
    assert value(b, "pendctl_loop_cycles_total") > value(a, "pendctl_loop_cycles_total") + 20
    st = d.status()
    assert value(b, "pendctl_state", state=st["state"]) == 1.0
    assert sum(value(b, "pendctl_state", state=s) for s in ("IDLE", "RUNNING", "FAULT")) == 1.0
    assert value(b, "pendctl_build_info", version=__import__("pendctl").__version__) == 1.0
    sha = hashlib.sha256(Path(CONFIG).read_bytes()).hexdigest()
    assert value(b, "pendctl_config_info", sha256=sha, path=str(CONFIG)) == 1.0
    assert value(b, "pendctl_backend_info", backend="sim", simulated="true") == 1.0
    assert 4.0 <= value(b, "pendctl_valve_volts") <= 6.0 or st["state"] != "RUNNING"
    assert abs(value(b, "pendctl_angle_radians")) < 0.1
    assert value(b, "pendctl_uptime_seconds") > 0.5
    # the daemon's process figures, read by the exporter from /proc/<daemon pid>
    rss = int(proc_status(d.p.pid, "VmRSS").split()[0]) * 1024
    assert 0.7 * rss < value(b, "process_resident_memory_bytes") < 1.4 * rss
    assert value(b, "pendctl_loop_missed_periods_total") >= value(b, "pendctl_loop_overruns_total") >= 0


def test_a_trip_moves_the_counter_and_the_state(served):
    d, port = served
    before = scrape(port)
    assert (value(before, "pendctl_trips_total", reason="stroke") or 0.0) == 0.0
    d.ask("flick", dw=3.0)
    d.wait_state("FAULT")
    end = time.monotonic() + 10
    while time.monotonic() < end:
        after = scrape(port)
        if value(after, "pendctl_trips_total", reason="stroke") == 1.0:
            break
        time.sleep(0.1)
    assert value(after, "pendctl_trips_total", reason="stroke") == 1.0, after["_text"][:2000]
    assert value(after, "pendctl_state", state="FAULT") == 1.0
    assert value(after, "pendctl_state_code") == 2.0
    assert abs(value(after, "pendctl_valve_volts") - 5.0) < 0.01  # the null


def test_the_exporter_is_its_own_process_off_the_loops_cpu_and_not_real_time(served):
    d, port = served
    st = d.status()
    pid = st["metrics"]["pid"]
    assert pid and pid != d.p.pid
    assert int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1]) == d.p.pid
    assert "pendctl.daemon.exporter" in Path(f"/proc/{pid}/cmdline").read_text()
    assert os.sched_getscheduler(pid) == os.SCHED_OTHER
    assert os.getpriority(os.PRIO_PROCESS, pid) > os.getpriority(os.PRIO_PROCESS, d.p.pid)  # niced
    assert proc_status(pid, "VmLck") == "0 kB"
    # no capability where the network reaches (the unit's ambient CAP_SYS_RAWIO: the valve's ports)
    for caps in ("CapInh", "CapPrm", "CapEff", "CapAmb"):
        assert int(proc_status(pid, caps), 16) == 0, (caps, proc_status(d.p.pid, caps))
    applied = {s["step"] for s in st["realtime"] if s["applied"]}
    if "sched_fifo" in applied:  # the loop (the daemon's main thread) is, where it may be
        assert os.sched_getscheduler(d.p.pid) == os.SCHED_FIFO
    if "mlockall" in applied:
        assert proc_status(d.p.pid, "VmLck") != "0 kB"
    if PIN:
        assert "affinity" in applied and os.sched_getaffinity(d.p.pid) == {CPUS[-1]}
        assert CPUS[-1] not in os.sched_getaffinity(pid)
    # and it is what answers on the port
    conns = subprocess.run(["ss", "-Htlnp", f"sport = :{port}"], capture_output=True, text=True)
    if conns.returncode == 0 and conns.stdout:
        assert f"pid={pid}," in conns.stdout and f"pid={d.p.pid}," not in conns.stdout


def test_the_dashboard_names_only_metrics_the_endpoint_exports(served):
    _, port = served
    text = scrape(port)["_text"]
    exported = set(re.findall(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(?:\{| )", text, re.M))
    exported |= set(re.findall(r"^# TYPE (\S+) ", text, re.M))  # a counter before its first sample
    dash = json.loads(DASHBOARD.read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p.get("targets", [])]
    exprs += [v["definition"] for v in dash["templating"]["list"] if "definition" in v]
    assert len(exprs) >= 15
    named = set()
    for e in exprs:
        no_strings = re.sub(r'"[^"]*"', '""', e)
        no_labels = re.sub(r"\{[^}]*\}", "", no_strings)
        no_ranges = re.sub(r"\[[^\]]*\]", "", no_labels)
        named |= {w for w in re.findall(r"[a-zA-Z_:][a-zA-Z0-9_:]*", no_ranges) if w.startswith("pendctl_")}
    assert named, exprs
    missing = named - exported
    assert not missing, (missing, sorted(exported))
    # and it shows the families the issue asks for
    for want in ("pendctl_state_code", "pendctl_trips_total", "pendctl_loop_overruns_total",
                 "pendctl_loop_missed_periods_total", "pendctl_loop_wake_latency_seconds_bucket",
                 "pendctl_loop_compute_seconds_bucket", "pendctl_valve_volts", "pendctl_angle_radians",
                 "pendctl_slider_meters", "pendctl_uptime_seconds", "pendctl_build_info",
                 "pendctl_config_info"):
        assert want in named, want


def fresh_scrape(port: int, timeout: float = 20.0) -> dict:
    """A scrape that waits out 503s (a daemon or an exporter just resumed)."""
    end = time.monotonic() + timeout
    while True:
        try:
            return scrape(port)
        except urllib.error.HTTPError as err:
            assert err.code == 503 and time.monotonic() < end, err
            time.sleep(0.1)


@pytest.mark.slow
def test_a_stopped_daemon_is_a_503_not_frozen_figures(served):
    """SIGSTOP the daemon: no snapshot comes, and after STALE_S the exporter answers 503 (the
    scraper marks the target down); SIGCONT: figures again."""
    d, port = served
    scrape(port)
    os.kill(d.p.pid, signal.SIGSTOP)
    try:
        time.sleep(STALE_S + 1.0)
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10)
        assert err.value.code == 503
        assert f"daemon {d.p.pid} sent no figures" in err.value.read().decode()
    finally:
        os.kill(d.p.pid, signal.SIGCONT)
    assert value(fresh_scrape(port), "pendctl_loop_cycles_total") > 0


@pytest.mark.slow
def test_the_exporter_stalled_or_killed_leaves_the_loop_running_and_dies_with_the_daemon(tmp_path):
    """SIGSTOP of the exporter: snapshots dropped and counted, the daemon unaffected. SIGKILL of
    it: the loop runs on at its rate, RUNNING, one event, a new exporter, counters monotonic.
    SIGKILL of the daemon: no exporter left (the restarted one, started by the monitor thread)."""
    port = free_port()
    with metrics_daemon(tmp_path, port) as d:
        d.wait_socket()
        d.wait_state("RUNNING")
        first = exporter_of(d)
        rate = d.status()["rate_hz"]
        os.kill(first, signal.SIGSTOP)
        try:
            end = time.monotonic() + 20
            while d.status()["metrics"]["dropped"] == 0:
                assert time.monotonic() < end, d.status()["metrics"]
                time.sleep(0.1)
            st = d.status()
            assert st["state"] == "RUNNING" and st["metrics"]["state"] == "up"
        finally:
            os.kill(first, signal.SIGCONT)
        before = fresh_scrape(port)  # it reads through what the socket held, to the newest
        st0, t0 = d.status(), time.monotonic()
        os.kill(first, signal.SIGKILL)
        states = set()
        end = time.monotonic() + 30
        while True:
            st = d.status()
            states.add(st["state"])
            m = st["metrics"]
            if m["state"] == "up" and m["pid"] != first:
                break
            assert time.monotonic() < end, m
            time.sleep(0.05)
        st1, t1 = d.status(), time.monotonic()
        assert states == {"RUNNING"}, states
        # its rate, within what this VM's stalls allow (at the loop's priority: no overrun storm)
        assert st1["loop"]["cycles"] - st0["loop"]["cycles"] >= 0.6 * rate * (t1 - t0)
        second = m["pid"]
        assert gone(first)
        died = [e for e in d.events() if e.get("event") == "metrics_exporter_died"]
        assert len(died) == 1 and died[0]["pid"] == first and "SIGKILL" in died[0]["reason"], died
        assert d.event("metrics_exporter_restarted")["pid"] == second
        after = fresh_scrape(port)  # the new exporter, the daemon's counts: nothing went back
        for name in ("pendctl_loop_cycles_total", "pendctl_loop_wake_latency_seconds_count",
                     "pendctl_loop_compute_seconds_count"):
            assert value(after, name) > value(before, name), name
        assert value(after, "pendctl_uptime_seconds") > value(before, "pendctl_uptime_seconds")
        assert st1["metrics"]["restarts"] == 1
        os.kill(d.p.pid, signal.SIGKILL)
        d.wait(10)
        assert gone(second), "a SIGKILLed daemon left its exporter running"
        assert refused(port)


@pytest.mark.slow
def test_an_exporter_that_keeps_dying_is_down_and_the_loop_runs_on(tmp_path):
    port = free_port()
    with metrics_daemon(tmp_path, port) as d:
        d.wait_socket()
        d.wait_state("RUNNING")
        pid = exporter_of(d)
        for _ in range(MAX_RESTARTS):
            os.kill(pid, signal.SIGKILL)
            pid = exporter_of(d, other_than=pid)
        os.kill(pid, signal.SIGKILL)
        end = time.monotonic() + 20
        while (m := d.status()["metrics"])["state"] != "down":
            assert time.monotonic() < end, m
            time.sleep(0.05)
        assert m["pid"] is None and m["restarts"] == MAX_RESTARTS and "SIGKILL" in m["last_failure"]
        assert d.event("metrics_down")["pid"] == pid
        assert len([e for e in d.events() if e.get("event") == "metrics_exporter_died"]) == MAX_RESTARTS
        assert refused(port)
        st = d.status()
        cycles = st["loop"]["cycles"]
        time.sleep(0.5)
        st = d.status()
        assert st["state"] == "RUNNING" and st["loop"]["cycles"] > cycles + 20
        from pendctl.daemon.monitor import format_line

        assert "metrics down" in format_line(st)


# ---------------------------------------------------------------------- the exporter alone
def exporter_cmd(fd: int, port: int, parent: int) -> list[str]:
    return [sys.executable, "-m", "pendctl.daemon.exporter", "--fd", str(fd), "--host", "127.0.0.1",
            "--port", str(port), "--parent", str(parent)]


def hello(conn: socket.socket) -> dict:
    conn.settimeout(30)
    return json.loads(conn.recv(1 << 16))


def test_the_exporter_ends_at_the_daemons_end_of_file():
    mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    port = free_port()
    with mine:
        p = subprocess.Popen(exporter_cmd(theirs.fileno(), port, os.getpid()), pass_fds=(theirs.fileno(),),
                             cwd=ROOT, stderr=subprocess.PIPE)
        theirs.close()
        try:
            assert hello(mine) == {"ok": True, "pid": p.pid}
            with pytest.raises(urllib.error.HTTPError) as err:  # listening, no snapshot yet
                urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10)
            assert err.value.code == 503
        except BaseException:
            p.kill()
            raise
    assert p.wait(10) == 0  # our end closed: its end of file
    assert p.stderr.read() == b""
    assert refused(port)


def test_the_exporter_ends_when_its_daemon_is_sigkilled_even_with_the_socket_held_open():
    """PR_SET_PDEATHSIG alone: a stand-in parent starts the exporter, this test holds the
    socketpair's other end open (no end of file can come); SIGKILL of the parent ends it."""
    mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    port = free_port()
    fd = theirs.fileno()
    parent = subprocess.Popen(
        [sys.executable, "-c", "import os, subprocess, sys, time\n"
         f"cmd = {exporter_cmd(fd, port, 0)!r}\ncmd[-1] = str(os.getpid())\n"
         f"subprocess.Popen(cmd, pass_fds=({fd},))\ntime.sleep(120)"],
        pass_fds=(fd,), cwd=ROOT)
    theirs.close()
    with mine:
        try:
            pid = hello(mine)["pid"]
        finally:
            parent.kill()
            parent.wait(10)
        assert gone(pid), "the exporter outlived its SIGKILLed parent"
        assert refused(port)


def test_the_exporter_says_the_library_is_missing_and_listens_nowhere(tmp_path):
    fake = tmp_path / "site" / "prometheus_client"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('not installed here')\n")
    mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    port = free_port()
    with mine:
        p = subprocess.run(exporter_cmd(theirs.fileno(), port, os.getpid()), pass_fds=(theirs.fileno(),),
                           cwd=ROOT, capture_output=True, timeout=60,
                           env={**os.environ, "PYTHONPATH": f"{fake.parent}:{ROOT}"})
        theirs.close()
        assert p.returncode == 2 and p.stderr == b"", p.stderr
        assert hello(mine) == {"error": "library", "detail": "not installed here"}


def test_metrics_are_off_by_default():
    assert DaemonConfig().metrics.enabled is False
    assert DaemonConfig().metrics.listen.startswith("127.0.0.1:")


def test_a_port_taken_is_one_line_and_the_valve_untouched(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        r = pendctl("start", "--config", str(CONFIG), "--set", f"daemon.socket={tmp_path / 's.sock'}",
                    "--set", f"daemon.flight_recorder_dir={tmp_path}", "--set", "daemon.metrics.enabled=true",
                    "--set", f"daemon.metrics.listen=127.0.0.1:{port}")
    one_line_exit_2(r, "daemon.metrics.listen", str(port), "cannot listen")
    assert not (tmp_path / "s.sock").exists()  # the socket removed again, nothing was opened


@pytest.mark.slow
def test_the_library_missing_is_one_line(tmp_path):
    """A real import failure: a prometheus_client package on PYTHONPATH that raises ImportError."""
    fake = tmp_path / "site" / "prometheus_client"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('not installed here')\n")
    env = {**os.environ, "PYTHONPATH": f"{fake.parent}:{ROOT}"}
    r = subprocess.run([sys.executable, "-m", "pendctl", "start", "--config", str(CONFIG),
                        "--set", f"daemon.socket={tmp_path / 's.sock'}", "--set",
                        f"daemon.flight_recorder_dir={tmp_path}", "--set", "daemon.metrics.enabled=true"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)
    one_line_exit_2(r, "prometheus-client", "pendctl[metrics]")
    # what passes check-config starts: it refuses the same config with the same line
    c = subprocess.run([sys.executable, "-m", "pendctl", "check-config", "--config", str(CONFIG),
                        "--no-host-checks", "--set", "daemon.metrics.enabled=true"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)
    one_line_exit_2(c, "prometheus-client", "pendctl[metrics]")
    assert c.stderr == r.stderr


@pytest.mark.parametrize("listen", ["localhost", "127.0.0.1:0", "127.0.0.1:70000", "'[zz]:9108'", "a b:1"])
@pytest.mark.slow
def test_a_bad_listen_is_one_line(listen):
    one_line_exit_2(pendctl("check-config", "--config", str(CONFIG), "--no-host-checks",
                            "--set", f"daemon.metrics.listen={listen}"), "daemon.metrics.listen")


# ---------------------------------------------------------------------- the unit's drop-in
UNIT = ROOT / "systemd" / "pendctl.service"
DROP_IN = ROOT / "systemd" / "pendctl-metrics.conf"
ANALYZE = shutil.which("systemd-analyze")


def _settings(text: str) -> dict[str, list[str]]:
    keys: dict[str, list[str]] = {}
    for line in text.splitlines():
        if "=" in line and not line.lstrip().startswith(("#", ";")):
            k, v = line.split("=", 1)
            keys.setdefault(k.strip(), []).append(v.strip())
    return keys


def test_the_drop_in_opens_the_network_and_nothing_else():
    unit, drop = _settings(UNIT.read_text()), _settings(DROP_IN.read_text())
    assert set(drop) == {"PrivateNetwork", "RestrictAddressFamilies", "IPAddressAllow"}
    assert drop["PrivateNetwork"] == ["no"] and "AF_INET" in drop["RestrictAddressFamilies"][0]
    assert "localhost" in drop["IPAddressAllow"]
    # the default unit is untouched: no network unless the drop-in is installed
    assert unit["PrivateNetwork"] == ["yes"] and unit["RestrictAddressFamilies"] == ["AF_UNIX"]
    assert unit["IPAddressDeny"] == ["any"]


@pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed")
def test_the_unit_with_the_drop_in_verifies(tmp_path):
    """The unit with the drop-in's [Service] lines after its own (what systemd makes of a drop-in:
    list settings extended, the others replaced), Exec paths pointed at this machine's pendctl."""
    from tests.test_install import installed_copy

    text = installed_copy(tmp_path).read_text()  # the unit as installed, Exec at this pendctl
    service, install = text.split("[Install]")
    drop = DROP_IN.read_text().split("[Service]", 1)[1]
    merged = tmp_path / "pendctl.service"
    merged.write_text(f"{service}\n{drop}\n[Install]{install}")
    r = subprocess.run([ANALYZE, "verify", str(merged)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "pendctl.service" not in r.stderr, r.stderr
    r = subprocess.run([ANALYZE, "security", "--offline=true", str(merged)], capture_output=True,
                       text=True, timeout=120)
    m = re.search(r"Overall exposure level for pendctl\.service: (\d+\.\d+)", r.stdout)
    if m:
        print(f"exposure with the metrics drop-in: {m.group(1)}")
        assert float(m.group(1)) <= 3.0
