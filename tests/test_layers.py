"""Layers without circles: every module of pendctl imports on its own, and the daemon's parts
never import preflight (preflight uses them; the other way round would be a circle, as
supervisor.py and preflight.py were for ``telemetry_capacity``).

A circle shows only when one of its modules is imported first, in an interpreter that holds
none of them yet, so each module is imported in a process of its own: a fresh interpreter
imports the third-party libraries once (they are not what is under test, and reimporting scipy
93 times would take minutes), checks it holds nothing of pendctl or drivers, and forks a child
per module.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "pendctl"
SKIP = {"pendctl.__main__"}  # importing it runs the CLI

CHILD = r"""
import importlib, json, os, sys, traceback
for lib in ("numpy", "scipy.linalg", "scipy.optimize", "scipy.signal", "pydantic", "yaml",
            "structlog"):
    try:
        importlib.import_module(lib)
    except ImportError:
        pass
ours = sorted(m for m in sys.modules if m.split(".")[0] in ("pendctl", "drivers"))
if ours:
    print(json.dumps({"parent": ours}))
    sys.exit(1)
results = {}
for name in json.loads(sys.argv[1]):
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        try:
            importlib.import_module(name)
            msg = "ok"
        except ModuleNotFoundError as exc:
            top = (exc.name or "").split(".")[0]
            msg = ("optional " + exc.name) if top not in ("pendctl", "drivers") else traceback.format_exc()
        except BaseException:
            msg = traceback.format_exc()
        os.write(w, msg.encode())
        os.close(w)
        os._exit(0)
    os.close(w)
    chunks = []
    while True:
        b = os.read(r, 65536)
        if not b:
            break
        chunks.append(b)
    os.close(r)
    os.waitpid(pid, 0)
    results[name] = b"".join(chunks).decode() or "the child died"
print(json.dumps(results))
"""


def modules() -> list[str]:
    out = []
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts.pop()
        name = ".".join(parts)
        if name not in SKIP:
            out.append(name)
    return out


@pytest.mark.slow
def test_every_module_of_pendctl_imports_first_in_a_fresh_interpreter():
    names = modules()
    assert len(names) > 50 and "pendctl.daemon.supervisor" in names and "pendctl.preflight" in names
    proc = subprocess.run([sys.executable, "-c", CHILD, json.dumps(names)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    assert sorted(results) == sorted(names)
    failed = {n: r for n, r in results.items() if r != "ok" and not r.startswith("optional ")}
    assert not failed, "\n\n".join(f"import {n} first:\n{r}" for n, r in failed.items())


def imported_names(path: Path) -> set[str]:
    """Every module ``path`` imports (at any depth: lazy imports in functions count), absolute."""
    rel = path.relative_to(ROOT).with_suffix("").parts
    package = list(rel[:-1])  # a module's package, or the package an __init__ is
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)] if node.level > 1 else package
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # from pendctl import preflight
    return out


def test_no_part_of_the_daemon_imports_preflight():
    offenders = []
    for path in sorted((PKG / "daemon").rglob("*.py")):
        names = imported_names(path)
        if any(n == "pendctl.preflight" or n.startswith("pendctl.preflight.") for n in names):
            offenders.append(str(path.relative_to(ROOT)))
    assert not offenders, ("import pendctl.preflight (preflight uses the daemon, not the reverse): "
                           f"{offenders}")


def test_the_static_check_sees_every_spelling(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    d = tmp_path / "pendctl" / "daemon"
    d.mkdir(parents=True)
    spellings = ["from pendctl.preflight import preflight", "from pendctl import preflight",
                 "import pendctl.preflight", "from .. import preflight", "from ..preflight import x",
                 "def f():\n    from pendctl.preflight import check\n"]
    for i, src in enumerate(spellings):
        f = d / f"m{i}.py"
        f.write_text(src + "\n")
        assert "pendctl.preflight" in imported_names(f), src
    f = d / "clean.py"
    f.write_text("from pendctl.telemetry import telemetry_capacity\nfrom . import loop\n")
    assert not any(n.startswith("pendctl.preflight") for n in imported_names(f))


def test_telemetry_capacity_lives_beside_the_ring():
    from pendctl import preflight, telemetry
    from pendctl.daemon import bench, supervisor

    assert supervisor.telemetry_capacity is telemetry.telemetry_capacity
    assert bench.telemetry_capacity is telemetry.telemetry_capacity
    assert preflight.check_free_run is supervisor.check_free_run
    assert telemetry.telemetry_capacity(200.0, 30.0) == 7000
    assert telemetry.telemetry_capacity(1.0, 0.0) == 256
