"""The fitted values as a config fragment: ``include:``-able, and the same values as ``--set``.

A fragment is a YAML mapping of the keys identify fitted, each with its interval and source in
a comment, under a first line that marks it as this tool's (:data:`MARK`). It is written
atomically (a temporary file beside it, then renamed over it), and never over a file that is
not a fragment: not the config it was identified against, and not any file without the mark
(a person's commented config must never be rewritten). A config uses it with

    include: identified.yaml        # relative to the config's folder; its keys win

or, without editing the config, ``--set include=identified.yaml``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from pendctl.errors import UserError
from pendctl.ident.identify import Identified, fmt
from pendctl.outfile import write_text

MARK = "# pendctl identify: fitted values"


def fragment_text(result: Identified, config: Path, sources: list[str],
                  extra: tuple[tuple[str, str, str], ...] = ()) -> str:
    """``extra``: more (key, YAML value, comment) lines, e.g. the redesign's weights."""
    lines = [
        f"{MARK} ({time.strftime('%Y-%m-%d %H:%M:%S')})",
        f"# from {', '.join(sources)}, identified against {config}",
        "# use: `include: <this file>` in the config (its keys win over the config's), or",
        "#      --set include=<this file>; 95 % intervals and the held-out VAF beside each value",
    ]
    tree: dict = {}
    for key, e in result.chosen.items():
        node = tree
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        vaf = "" if e.vaf is None else f", VAF {100 * e.vaf:.1f} %"
        node[parts[-1]] = (f"{fmt(e.value)}", f"[{e.unit}] {fmt(e.low)} .. {fmt(e.high)} ({e.method}), "
                                              f"{e.experiment}: {e.source}{vaf}")
    for key, value, comment in extra:
        node = tree
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = (value, comment)

    def emit(node: dict, depth: int) -> None:
        for k, v in node.items():
            pad = "  " * depth
            if isinstance(v, dict):
                lines.append(f"{pad}{k}:")
                emit(v, depth + 1)
            else:
                lines.append(f"{pad}{k}: {v[0]}  # {v[1]}")

    emit(tree, 0)
    return "\n".join(lines) + "\n"


def _same(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def write_fragment(target: str, text: str, config: Path) -> None:
    """Write ``text`` to ``target`` atomically; refuse the config itself and any non-fragment."""
    path = Path(target)
    where = f"pendctl identify: --write {target}"
    if _same(path, config) or path.resolve() == config.resolve():
        raise UserError(f"{where}: is the config file (--config); expected a fragment of its own, e.g. "
                        f"{config.parent / 'identified.yaml'} (the config is never rewritten)")
    if path.is_dir():
        raise UserError(f"{where}: is a directory, expected a file name")
    if not path.parent.is_dir():
        raise UserError(f"{where}: no such folder {path.parent}")
    if path.exists() or path.is_symlink():
        try:
            with open(path, encoding="utf-8", errors="replace") as f:
                first = f.readline(200) if path.is_file() else ""
        except OSError as exc:
            raise UserError(f"{where}: cannot read it ({exc.strerror}) to check it is a fragment") from None
        if not first.startswith(MARK):
            raise UserError(f"{where}: exists and is not a fragment pendctl identify wrote (its first line "
                            f"is not {MARK!r}); choose another name, the file is left alone")
    try:
        write_text(path, text)  # a reader sees the old fragment or the new, never half
    except OSError as exc:
        raise UserError(f"{where}: cannot write ({exc.strerror})") from None
