"""The fast tier, and the check that it still reaches every module.

    .venv/bin/python tools/fast_tier.py [PYTEST ARGS...]

runs ``pytest -q -n 2 -m "not slow"`` (README's fast tier) with
``PENDCTL_MODULES_LOG`` set, so every test process (each xdist worker) writes the pendctl and
drivers modules it imported at the end of its session (tests/conftest.py), and then names each
module of pendctl/ and drivers/ that no test process of the fast tier imported. Exit status:
pytest's if it failed, else 1 if a module was missed, else 0.

Imported in a test process means a test's own code reached it, not only a ``python -m pendctl``
subprocess: the fast tier's in-process tests call into it.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("pendctl", "drivers")
FAST = ["-q", "-n", "2", "-m", "not slow"]  # the soak is marked slow too


def modules_on_disk() -> set[str]:
    out = set()
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            parts = list(f.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out.add(".".join(parts))
    return out


def main(argv: list[str]) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "modules"
        log.touch()
        env = {**os.environ, "PENDCTL_MODULES_LOG": str(log)}
        rc = subprocess.run([sys.executable, "-m", "pytest", *FAST, *argv], cwd=ROOT, env=env).returncode
        imported = set(log.read_text().split())
    # pendctl/__main__.py is `python -m pendctl`: only ever run as a script (the CLI tests)
    missed = sorted(modules_on_disk() - imported - {"pendctl.__main__"})
    for m in missed:
        print(f"fast tier: no test process imported {m}")
    if not missed:
        print(f"fast tier: every module of {', '.join(PACKAGES)} imported "
              f"({len(modules_on_disk())} modules)")
    return rc or (1 if missed else 0)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
