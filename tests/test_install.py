"""The install story agrees with itself: README's commands, .ci/run, scripts/bootstrap.sh,
scripts/install-lab.sh, the unit, the sysusers file and the udev rule.

Everything is parsed from the files (nothing here repeats a path they hold): the unit's Exec
lines must run the venv the install script makes, as the user the sysusers file creates, with
the config the script installs; README's lab steps must be the script's steps, in order.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path, PurePosixPath

import pytest

from pendctl.config import load_config

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
UNIT = ROOT / "systemd" / "pendctl.service"
SYSUSERS = ROOT / "systemd" / "pendctl.sysusers"
UDEV = ROOT / "systemd" / "60-pendctl.rules"
BOOTSTRAP = ROOT / "scripts" / "bootstrap.sh"
INSTALL = ROOT / "scripts" / "install-lab.sh"
EXEC_KEYS = ("ExecStart", "ExecStop", "ExecStopPost")


# ---------------------------------------------------------------------------- parsers
def unit_keys(text: str | None = None) -> dict[str, list[str]]:
    """The unit's ``Key=value`` lines: key -> values in order (comments skipped)."""
    keys: dict[str, list[str]] = {}
    for line in (UNIT.read_text() if text is None else text).splitlines():
        if "=" in line and not line.lstrip().startswith(("#", ";")):
            k, v = line.split("=", 1)
            keys.setdefault(k.strip(), []).append(v.strip())
    return keys


def exec_argv(value: str) -> list[str]:
    """An Exec*= value as argv, without systemd's prefixes (- @ : + !)."""
    return shlex.split(value.lstrip("-@:+!"))


def unit_executable() -> str:
    """The one program all three Exec lines run."""
    keys = unit_keys()
    paths = {exec_argv(keys[k][0])[0] for k in EXEC_KEYS}
    assert len(paths) == 1, paths
    return paths.pop()


def installed_copy(tmp_path: Path) -> Path:
    """The unit with its Exec program replaced by this checkout's pendctl (verify checks that
    the program exists): the venv's console script beside the running python, else PATH's."""
    beside = Path(sys.executable).parent / "pendctl"
    exe = str(beside) if beside.exists() else shutil.which("pendctl")
    if exe is None:
        pytest.skip("no pendctl script beside this python nor on PATH (pip install -e .)")
    out = tmp_path / UNIT.name
    out.write_text(UNIT.read_text().replace(unit_executable(), exe))
    return out


def install_steps() -> list[list[str]]:
    """What `scripts/install-lab.sh --dry-run` says it would run: argv per command line."""
    r = subprocess.run(["sh", str(INSTALL), "--dry-run"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    return [shlex.split(line) for line in r.stdout.splitlines() if line and not line.startswith("#")]


def find_step(steps: list[list[str]], *prefix: str) -> list[str]:
    found = [s for s in steps if s[: len(prefix)] == list(prefix)]
    assert len(found) == 1, (prefix, found)
    return found[0]


def installs(steps: list[list[str]], source: str) -> str:
    """Where the script's `install ... SOURCE DEST` puts ``source``."""
    for s in steps:
        if "install" in s and source in s:
            return s[s.index(source) + 1]
    raise AssertionError(f"the install script does not install {source}")


def sysusers() -> dict[str, list[list[str]]]:
    """sysusers.d lines by type (g, u, m): their fields."""
    out: dict[str, list[list[str]]] = {}
    for line in SYSUSERS.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            f = shlex.split(line)
            out.setdefault(f[0], []).append(f[1:])
    return out


def readme_section(title: str) -> str:
    """README's ``## title`` up to the next heading (## or ###)."""
    text = README.read_text()
    start = text.index(f"\n## {title}\n") + 1
    m = re.compile(r"^#{2,3} ", re.M).search(text, start + 1)
    return text[start: m.start() if m else None]


def sh_blocks(text: str) -> list[str]:
    """Command lines of the ```sh blocks (comments and blank lines dropped)."""
    lines = []
    for block in re.findall(r"```sh\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            line = line.split(" #", 1)[0].strip()
            if line and not line.startswith("#"):
                lines.append(line)
    return lines


def readme_top_commands() -> list[str]:
    """The indented command lines before README's first section: run the daemon, run the tests."""
    head = README.read_text().split("\n## ", 1)[0]
    return [line.strip() for line in head.splitlines() if line.startswith("    ") and line.strip()]


# ---------------------------------------------------------------------------- README and CI
def test_readme_top_commands_use_the_bootstrap_and_ci_runs_the_test_one_verbatim():
    run, tests = readme_top_commands()
    for cmd in (run, tests):
        first = shlex.split(cmd.split("&&")[0])
        assert first[:2] == ["sh", "scripts/bootstrap.sh"], cmd  # no system-wide pip (PEP 668)
        assert (ROOT / first[1]).is_file()
    assert "pendctl start" in run and "pytest" in tests
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert tests in [line.strip() for line in ci if not line.lstrip().startswith("#")]


def test_readme_lab_steps_are_the_install_scripts_steps_in_order():
    section = readme_section("Installing on the lab PC")
    readme = [shlex.split(line.replace("sudo ", "")) for line in sh_blocks(section)]
    assert readme == install_steps()
    assert "sh scripts/install-lab.sh --dry-run" in section


# ---------------------------------------------------------------------------- the script and the unit
def test_the_unit_runs_the_venv_the_script_makes():
    steps = install_steps()
    venv = find_step(steps, "sh", "scripts/bootstrap.sh")
    assert "--no-editable" in venv  # the lab runs an installed copy, not the checkout
    exe = PurePosixPath(venv[venv.index("--venv") + 1]) / "bin" / "pendctl"
    assert unit_executable() == str(exe)
    # the operators' PATH link and the script's own check-config run the same program
    assert find_step(steps, "ln")[-2:] == [str(exe), "/usr/local/bin/pendctl"]
    check = find_step(steps, "runuser")
    assert str(exe) in check and "check-config" in check
    # the unit's Documentation= is a file the script installs
    docs = [d for d in unit_keys()["Documentation"][0].split() if d.startswith("file://")]
    assert docs and docs[0].removeprefix("file://") == installs(steps, "README.md")


def test_the_config_the_unit_reads_is_the_one_the_script_installs_and_fits_the_unit():
    steps = install_steps()
    keys = unit_keys()
    conf = installs(steps, "config/lab.yaml")
    for k in EXEC_KEYS:
        argv = exec_argv(keys[k][0])
        assert argv[argv.index("--config") + 1] == conf, k
    check = find_step(steps, "runuser")
    assert check[check.index("--config") + 1] == conf
    # config/lab.yaml's paths are the unit's runtime and state folders, its group the user's
    d = load_config(ROOT / "config" / "lab.yaml").config.daemon
    run_dir = PurePosixPath("/run") / keys["RuntimeDirectory"][0]
    state_dir = PurePosixPath("/var/lib") / keys["StateDirectory"][0]
    assert PurePosixPath(d.socket).parent == run_dir
    assert PurePosixPath(d.flight_recorder_dir) == state_dir
    assert d.socket_group == keys["Group"][0]


def test_sysusers_creates_the_units_user_groups_and_state_folder():
    su = sysusers()
    keys = unit_keys()
    (user, uid_gid, _gecos, home, shell), = su["u"]
    group = uid_gid.split(":", 1)[1]
    assert [user, group] == [keys["User"][0], keys["Group"][0]]
    assert [group, "-"] in su["g"]
    assert set(keys["SupplementaryGroups"][0].split()) == {m[1] for m in su["m"] if m[0] == user}
    assert home == "/var/lib/" + keys["StateDirectory"][0] and shell.endswith("nologin")
    steps = install_steps()
    conf = installs(steps, "systemd/pendctl.sysusers")
    assert conf.startswith("/usr/lib/sysusers.d/") and conf.endswith(".conf")
    assert find_step(steps, "systemd-sysusers") == ["systemd-sysusers", conf]
    state = find_step(steps, "install", "-d", "-o")  # the StateDirectory, made before check-config
    assert state[state.index("-o") + 1] == user and state[state.index("-g") + 1] == group
    assert state[state.index("-m") + 1] == keys["StateDirectoryMode"][0] and state[-1] == home


def test_the_udev_rule_gives_the_units_group_the_device_the_unit_allows():
    rule = [line for line in UDEV.read_text().splitlines() if line and not line.startswith("#")]
    assert len(rule) == 1
    fields = dict(re.findall(r'(\w+)=="?([^",]*)"?', rule[0]))
    assigned = dict(re.findall(r'(\w+)="([^"]*)"', rule[0].replace("==", "~~")))
    assert fields["KERNEL"] == "port" and fields["SUBSYSTEM"] == "mem"
    keys = unit_keys()
    assert assigned["GROUP"] == keys["Group"][0] and assigned["MODE"] == "0660"
    assert "/dev/port rw" in keys["DeviceAllow"]
    dest = installs(install_steps(), "systemd/60-pendctl.rules")
    assert dest == f"/etc/udev/rules.d/{UDEV.name}"  # udev reads only *.rules, in name order


def test_the_script_installs_verifies_and_enables_the_unit_it_ships():
    steps = install_steps()
    dest = installs(steps, "systemd/pendctl.service")
    assert dest == f"/etc/systemd/system/{UNIT.name}"
    verify = find_step(steps, "systemd-analyze", "verify")
    assert verify[-1] == dest
    assert find_step(steps, "systemctl", "enable") == ["systemctl", "enable", UNIT.name]
    # enabled only after it is in place and verified; the config checked before that
    order = [steps.index(s) for s in (find_step(steps, "runuser"), verify,
                                      find_step(steps, "systemctl", "enable"))]
    assert order == sorted(order)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_the_scripts_verify_command_passes_on_the_unit(tmp_path):
    """The script's own `systemd-analyze verify` line, on the unit (its program made this
    checkout's pendctl, which verify checks exists)."""
    verify = find_step(install_steps(), "systemd-analyze", "verify")
    r = subprocess.run([*verify[:-1], str(installed_copy(tmp_path))], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert UNIT.name not in r.stderr, r.stderr  # no warnings about our unit


def test_install_script_refuses_a_non_root_run_and_unknown_arguments():
    r = subprocess.run(["sh", str(INSTALL), "--frobnicate"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--dry-run" in r.stderr
    if shutil.which("setpriv") and subprocess.run(["id", "-u"], capture_output=True,
                                                  text=True).stdout.strip() == "0":
        # the script on stdin: the checkout may sit where nobody cannot read (/root)
        r = subprocess.run(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "sh", "-s"],
                           input=INSTALL.read_text(), capture_output=True, text=True, timeout=30,
                           cwd="/")
        assert r.returncode == 2 and "run as root" in r.stderr and r.stdout == "", (r.stdout, r.stderr)


# ---------------------------------------------------------------------------- the bootstrap, for real
def test_bootstrap_says_in_one_line_what_to_install_when_there_is_no_python(tmp_path):
    env = {"PATH": "/usr/bin:/bin", "PYTHON": str(tmp_path / "python3")}
    r = subprocess.run(["sh", str(BOOTSTRAP), "--venv", str(tmp_path / "v")], capture_output=True,
                       text=True, timeout=30, env=env)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "apt-get install python3" in lines[0], r.stderr
    assert not (tmp_path / "v").exists()


def test_bootstrap_refuses_to_replace_a_folder_that_is_not_a_venv(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    r = subprocess.run(["sh", str(BOOTSTRAP), "--venv", str(tmp_path / "mine")], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 1 and "not a virtual environment" in r.stderr, r.stderr
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


SYSTEM_PY = Path("/usr/bin/python3")


@pytest.mark.slow
@pytest.mark.skipif(not list(Path("/usr/lib").glob("python3*/EXTERNALLY-MANAGED")),
                    reason="no externally managed (PEP 668) system python here")
@pytest.mark.slow
def test_bootstrap_installs_where_the_system_pip_is_refused(tmp_path):
    """The README's situation on Debian 12: the system python refuses pip (PEP 668); the
    bootstrap makes a venv with it and installs pendctl there, and a second run keeps it."""
    refused = subprocess.run([str(SYSTEM_PY), "-m", "pip", "install", "--no-deps", "."], cwd=ROOT,
                             capture_output=True, text=True, timeout=120)
    if "No module named pip" in refused.stderr:
        pytest.skip("the system python has no pip to be refused")
    assert refused.returncode != 0 and "externally-managed-environment" in refused.stderr
    venv = tmp_path / "venv"
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
    env.update(PATH="/usr/bin:/bin", PYTHON=str(SYSTEM_PY))  # a stock shell's python3
    made = subprocess.run(["sh", str(BOOTSTRAP), "--venv", str(venv), "--no-editable"], capture_output=True,
                          text=True, timeout=600, env=env)
    assert made.returncode == 0, made.stderr[-3000:]
    assert f"pendctl installed in {venv}" in made.stdout
    r = subprocess.run([str(venv / "bin" / "pendctl"), "check-config", "--config",
                        str(ROOT / "config" / "pendulum.yaml")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.startswith("config ok"), r.stderr
    again = subprocess.run(["sh", str(BOOTSTRAP), "--venv", str(venv), "--no-editable"],
                           capture_output=True, text=True, timeout=600, env=env)
    assert again.returncode == 0 and "(kept;" in again.stdout, again.stderr[-3000:]


def test_readme_fast_tier_is_the_one_tools_fast_tier_runs():
    """README's fast tier and tools/fast_tier.py (which checks it imports every module) agree."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("fast_tier", ROOT / "tools" / "fast_tier.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    lines = [line.strip() for line in readme_section("Tests").splitlines() if line.startswith("    ")]
    fast = [shlex.split(line.split(" #", 1)[0]) for line in lines if "not slow" in line]
    assert fast and fast[0][:3] == [".venv/bin/python", "-m", "pytest"], lines
    assert fast[0][3:] == mod.FAST
    assert "tools/fast_tier.py" in readme_section("Tests")
