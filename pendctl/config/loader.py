"""Loading: YAML to a validated :class:`Config`, a base config it extends, included fragments,
``--set`` overrides, one-line errors.

A config file is input a user (or anyone who can write the file) controls, so
reading it is bounded: a regular file only (a FIFO would block, /dev/zero never
ends), at most :data:`MAX_BYTES`, at most :data:`MAX_NODES` YAML nodes with every
alias counted at its expanded size (a billion-laughs file is refused in
milliseconds), at most :data:`MAX_DEPTH` levels of nesting, integers of at most
:data:`MAX_INT_DIGITS` digits, and no key twice in one mapping. The same YAML
reader parses ``--set`` values.
"""

from __future__ import annotations

import difflib
import os
import re
import reprlib
import stat
import typing
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from pendctl.config.backend import MOVED_TO_RIG, SimConfig
from pendctl.config.root import Config
from pendctl.errors import ConfigError

MAX_BYTES = 1_000_000  # a config is a few kB
MAX_NODES = 10_000  # a full config is ~250 nodes
MAX_DEPTH = 32  # the deepest key (controller.lqr.Q[i][j]) is 5 levels down
MAX_INT_DIGITS = 30  # the widest integer key (rig.seed) has 20
MAX_EXTENDS = 8  # bases in one chain (the shipped variants extend pendulum.yaml directly)


class YAMLRefused(yaml.MarkedYAMLError):
    """Valid YAML this reader will not build: too big, too deep, a duplicate key."""


class _Loader(yaml.SafeLoader):
    """SafeLoader with the bounds above, that also reads ``1e5`` as a float (YAML 1.2 style).

    PyYAML follows YAML 1.1, where an exponent needs a sign and a dot (``1.0e+5``);
    config files written by people say ``1e5``, and reading that as a string would
    be a trap.
    """

    def __init__(self, stream: str):
        super().__init__(stream)
        self._nodes = 0  # nodes composed, an alias counted at its expanded size
        self._sizes: dict[int, int] = {}  # id(node) -> expanded size, once composed
        self._path: list[str | None] = []  # keys/indices down to the node being composed

    def _charge(self, n: int, mark: yaml.Mark) -> None:
        self._nodes += n
        if self._nodes > MAX_NODES:
            raise YAMLRefused(problem=f"more than {MAX_NODES} values (aliases counted at their "
                              "expanded size), expected a config of a few hundred", problem_mark=mark)

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            node = super().compose_node(parent, index)
            size = self._sizes.get(id(node))
            if size is None:
                raise YAMLRefused(problem=f"alias *{event.anchor} refers to a collection that contains "
                                  "it, expected a non-recursive alias", problem_mark=event.start_mark)
            self._charge(size, event.start_mark)
            return node
        if len(self._path) >= MAX_DEPTH:
            raise YAMLRefused(problem=f"nesting deeper than {MAX_DEPTH} levels, expected a config "
                              "(5 levels at most)", problem_mark=self.peek_event().start_mark)
        label = index.value if isinstance(index, yaml.ScalarNode) else (
            f"[{index}]" if isinstance(index, int) else None)
        self._path.append(label)
        before = self._nodes
        try:
            node = super().compose_node(parent, index)
        finally:
            self._path.pop()
        self._charge(1, node.start_mark)
        self._sizes[id(node)] = self._nodes - before
        return node

    def compose_mapping_node(self, anchor: str | None) -> yaml.MappingNode:
        node = super().compose_mapping_node(anchor)
        first: dict[tuple[str, str], yaml.Node] = {}
        for key, _ in node.value:
            if not isinstance(key, yaml.ScalarNode) or key.tag == "tag:yaml.org,2002:merge":
                continue
            seen = first.setdefault((key.tag, key.value), key)
            if seen is not key:
                dotted = ""
                for part in [*(p for p in self._path if p is not None), _short(key.value)]:
                    dotted += part if part.startswith("[") or not dotted else "." + part
                line = seen.start_mark.line + 1
                raise YAMLRefused(problem=f"{dotted}: duplicate key (first at line {line}), expected each "
                                  "key once (a second copy would silently win)", problem_mark=key.start_mark)
        return node

    def construct_yaml_int(self, node: yaml.ScalarNode) -> int:
        digits = sum(c.isalnum() for c in node.value)
        if digits > MAX_INT_DIGITS:
            raise YAMLRefused(problem=f"an integer of {digits} digits, expected at most {MAX_INT_DIGITS}",
                              problem_mark=node.start_mark)
        return super().construct_yaml_int(node)

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep)
        except (ValueError, OverflowError, TypeError) as exc:  # e.g. a date 2024-13-45
            raise YAMLRefused(problem=f"cannot read this value ({_short(str(exc))})",
                              problem_mark=node.start_mark) from None


_Loader.add_constructor("tag:yaml.org,2002:int", _Loader.construct_yaml_int)
_Loader.yaml_implicit_resolvers = {
    k: [r for r in v if r[0] != "tag:yaml.org,2002:float"]
    for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def yaml_load(text: str) -> Any:
    """One YAML document, bounded as the module says; raises a ``yaml.YAMLError``."""
    loader = _Loader(text)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


class _Short(reprlib.Repr):
    """repr with bounded work: a few items, a few levels, long strings and integers cut."""

    def __init__(self) -> None:
        super().__init__()
        self.maxlevel, self.maxlist, self.maxtuple, self.maxdict = 2, 6, 6, 4
        self.maxstring, self.maxother, self.maxlong = 60, 60, 40

    def repr_int(self, x: int, level: int) -> str:
        if x.bit_length() > 128:  # str() of a 5000-digit integer raises; never build it
            return f"an integer of ~{int(x.bit_length() * 0.30103)} digits"
        return super().repr_int(x, level)

    def repr_bool(self, x: bool, level: int) -> str:
        return "true" if x else "false"


_SHORT = _Short()


def _format_value(value: Any) -> str:
    """A value for an error line: at most ~60 characters, built without str() of the whole."""
    if value is None:
        return "null"
    if isinstance(value, float):
        return repr(value)
    text = _SHORT.repr(value)
    return text if len(text) <= 64 else text[:61] + "..."


def _short(text: str, limit: int = 80) -> str:
    """One line of at most ``limit`` characters."""
    text = " ".join(text[: limit * 4].split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---------------------------------------------------------------------- pydantic errors
def _section_type(annotation: Any) -> type[BaseModel] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        found = _section_type(arg)
        if found is not None:
            return found
    return None


def _walk(loc: tuple[Any, ...]) -> tuple[list[str], list[int], Any, type[BaseModel] | None]:
    """(key names, indices after the last key, FieldInfo of the last key, the model holding it).

    Union-branch tags pydantic puts in ``loc`` (``float``, ``list[float]``, ...) are not
    field names of the section they follow, so they are dropped here.
    """
    model: type[BaseModel] | None = Config
    names: list[str] = []
    indices: list[int] = []
    info, holder = None, None
    for item in loc:
        if isinstance(item, int):
            indices.append(item)
        elif model is not None and item in model.model_fields:
            holder, info = model, model.model_fields[item]
            names.append(item)
            indices = []
            model = _section_type(info.annotation)
        elif model is not None:  # a key the section does not have
            holder, info = model, None
            names.append(str(item))
            indices = []
            model = None
    return names, indices, info, holder


def _range_text(info: Any) -> str:
    lo = hi = None
    lo_open = hi_open = False
    metadata = list(getattr(info, "metadata", ()))
    for arg in typing.get_args(getattr(info, "annotation", None)):  # an optional key's range
        if typing.get_origin(arg) is typing.Annotated:
            metadata += [x for m in arg.__metadata__ for x in getattr(m, "metadata", [m])]
    for m in metadata:
        if getattr(m, "ge", None) is not None:
            lo = m.ge
        if getattr(m, "gt", None) is not None:
            lo, lo_open = m.gt, True
        if getattr(m, "le", None) is not None:
            hi = m.le
        if getattr(m, "lt", None) is not None:
            hi, hi_open = m.lt, True
    if lo is None or hi is None:
        return ""
    return f"a value in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


def _unknown_key(name: str, holder: type[BaseModel] | None) -> str:
    if holder is SimConfig and name in MOVED_TO_RIG:
        return f"moved to {MOVED_TO_RIG[name]}: the simulated rig is its own section now"
    keys = list(holder.model_fields) if holder is not None else []
    close = difflib.get_close_matches(name, keys, n=1, cutoff=0.6)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"got an unknown key, expected one of {', '.join(keys)}{hint}"


def _expected(err: dict[str, Any], info: Any, holder: type[BaseModel] | None, name: str) -> str:
    kind, msg = err["type"], err["msg"]
    if kind == "extra_forbidden":
        return _unknown_key(name, holder)
    if kind == "missing":
        return "a value (this key is required)"
    if kind == "finite_number":
        return "a finite number"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        text = _range_text(info)
        if text:
            return text
    for prefix in ("Input should be ", "Value error, ", "Assertion failed, "):
        if msg.startswith(prefix):
            msg = msg[len(prefix) :]
    return "null" if msg == "None" else msg


def _blamed(path: str, overridden: set[str]) -> bool:
    """Whether ``path`` is a key an override set, inside one, or a section holding one."""
    return any(p == path or p.startswith(path + ".") or path.startswith(p + ".") or
               path.startswith(p + "[") for p in overridden)


def _error_lines(exc: ValidationError, source: str, overridden: set[str],
                 included: dict[str, set[str]] | None = None) -> list[str]:
    """One line per key: union branches that all failed become one "expected A or B"."""
    grouped: dict[str, list[Any]] = {}  # key -> [display path, got, [expected...], where]

    def blame(path: str) -> str:  # --set, else the included file that set it, else the file
        if _blamed(path, overridden):
            return "--set"
        return next((f for f, keys in (included or {}).items() if _blamed(path, keys)), source)

    for err in exc.errors(include_url=False):
        names, indices, info, holder = _walk(err["loc"])
        key = ".".join(names) or "(top level)"
        path = key + "".join(f"[{i}]" for i in indices)
        msg = _expected(err, info, holder, names[-1] if names else "")
        where = blame(path)
        if err["type"] == "value_error" and ": got " in msg and not msg.startswith("got "):
            # a model validator that names its own key (relative to its section) and value; the
            # rule spans keys, so an override anywhere in its section shares the blame
            sub, rest = msg.split(": got ", 1)
            full = f"{key}.{sub}" if names and not sub.startswith(key) else sub
            where = blame(full)
            scope = [k for k in overridden if not names or k == key or k.startswith(key + ".")]
            if where != "--set" and scope:
                where = f"{source} with --set {', '.join(sorted(scope))}"
            entry = [full, None, [f"got {rest}"], where]
        elif err["type"] in ("value_error", "extra_forbidden"):
            entry = [path, None, [msg], where]  # a field validator's text, or an unknown key
        else:
            got = "nothing" if err["type"] == "missing" else _format_value(err.get("input"))
            entry = [path, got, [msg], where]
        old = grouped.get(entry[0].split("[")[0])
        if old is None:
            grouped[entry[0].split("[")[0]] = entry
        elif old[0] == entry[0] and old[1] is not None and entry[2][0] not in old[2]:
            old[2].extend(entry[2])  # another union branch of the same value
    lines = []
    for path, got, expected, where in grouped.values():
        text = expected[0] if got is None else f"got {got}, expected {' or '.join(expected)}"
        lines.append(f"config error: {where}: {path}: {text}")
    return lines


# ---------------------------------------------------------------------- reading
def _yaml_error_line(src: str, exc: yaml.YAMLError) -> str:
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "somewhere"
        problem = _short(str(exc.problem or exc.context), 200)
        if isinstance(exc, YAMLRefused):
            return f"config error: {src}: {where}: {problem}"
        return f"config error: {src}: {where}: YAML syntax error ({problem}), expected valid YAML"
    if isinstance(exc, yaml.reader.ReaderError):
        return (f"config error: {src}: position {exc.position}: {_short(exc.reason)} "
                f"(character #x{exc.character if isinstance(exc.character, int) else 0:04x}), "
                "expected printable text")
    return f"config error: {src}: YAML error ({_short(str(exc))}), expected valid YAML"


_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def read_bounded(path: Path, what: str, limit: int = MAX_BYTES) -> bytes:
    """At most ``limit`` bytes of a regular file; a FIFO, a device or a bigger file is refused.

    ``os.stat`` first (opening a FIFO would block), then the file opened non-blocking and
    checked again (it may have been swapped since), then at most ``limit + 1`` bytes read.
    Raises :class:`ConfigError` with ``what`` (e.g. "config error: FILE") leading the line.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ConfigError(f"{what}: no such file, expected a YAML config file") from None
    except (OSError, ValueError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else str(exc)
        raise ConfigError(f"{what}: cannot read ({reason}), expected a YAML file") from None
    if stat.S_ISDIR(st.st_mode):
        raise ConfigError(f"{what}: is a directory, expected a YAML config file")
    for test, kind in _KINDS:
        if test(st.st_mode):
            raise ConfigError(f"{what}: is {kind}, expected a regular file")
    if st.st_size > limit:
        raise ConfigError(f"{what}: is {st.st_size} bytes, expected at most {limit} (a config is a few kB)")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | os.O_NOCTTY)
    except OSError as exc:
        raise ConfigError(f"{what}: cannot read ({exc.strerror}), expected a YAML file") from None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ConfigError(f"{what}: is not a regular file (it changed while opening), expected one")
        try:
            data = f.read(limit + 1)
        except OSError as exc:
            raise ConfigError(f"{what}: cannot read ({exc.strerror}), expected a YAML file") from None
    if len(data) > limit:
        raise ConfigError(f"{what}: is more than {limit} bytes, expected a config of a few kB")
    return data


def _read_yaml(path: Path) -> dict[str, Any]:
    src = str(path)
    data = read_bounded(path, f"config error: {src}")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config error: {src}: byte {exc.start}: not UTF-8 text "
                          f"(0x{data[exc.start]:02x}), expected a YAML file") from None
    try:
        doc = yaml_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(_yaml_error_line(src, exc)) from None
    if doc is None:
        raise ConfigError(f"config error: {src}: got an empty file, expected a YAML mapping")
    if not isinstance(doc, dict):
        raise ConfigError(
            f"config error: {src}: got a {type(doc).__name__} at the top level, "
            "expected a YAML mapping of sections (plant, valve, ...)"
        )
    return doc


def parse_override(text: str) -> tuple[list[str], Any]:
    """``key.path=value`` -> (["key", "path"], value parsed as YAML)."""
    key, sep, raw = text.partition("=")
    shown = _short(repr(text))
    if not sep or not key.strip():
        raise ConfigError(f"config error: --set {shown}: expected key.path=value")
    parts = key.strip().split(".")
    if len(parts) > MAX_DEPTH:
        raise ConfigError(f"config error: --set {_short(key)}: got {len(parts)} key parts, expected at "
                          f"most {MAX_DEPTH}")
    if any(not p for p in parts):
        raise ConfigError(f"config error: --set {shown}: expected key.path=value (empty key part)")
    if len(raw) > MAX_BYTES:
        raise ConfigError(f"config error: --set {_short(key)}: got {len(raw)} characters, expected a "
                          f"value of at most {MAX_BYTES}")
    try:
        value = yaml_load(raw) if raw.strip() else None
    except yaml.YAMLError as exc:
        why = _yaml_error_line("--set", exc).split(": ", 2)[-1]
        raise ConfigError(f"config error: --set {_short(key)}: got {_format_value(raw)}, expected a "
                          f"YAML value ({why})") from None
    return parts, value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> set[str]:
    """Write each override into the raw mapping; returns the dotted paths touched."""
    touched = set()
    for text in overrides:
        parts, value = parse_override(text)
        node = data
        for i, part in enumerate(parts[:-1]):
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                raise ConfigError(
                    f"config error: --set {'.'.join(parts[: i + 1])}: got {_format_value(child)}, "
                    "expected a section to set a key inside"
                )
            node = child
        node[parts[-1]] = value
        touched.add(".".join(parts))
    return touched


def _leaves(data: dict[str, Any], prefix: str = "") -> set[str]:
    out: set[str] = set()
    for k, v in data.items():
        key = f"{prefix}{k}"
        out |= _leaves(v, key + ".") if isinstance(v, dict) and v else {key}
    return out


def _merge(base: dict[str, Any], over: dict[str, Any]) -> None:
    """``over`` laid on ``base`` in place: mappings merge key by key, anything else replaces."""
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _merge(base[k], v)
        else:
            base[k] = v


def _includes(data: dict[str, Any], p: Path, overrides: list[str]) -> list[Path]:
    """The files ``include:`` names, relative to the config's folder; a ``--set include=...`` wins,
    relative to the folder it is run in (a path typed on the command line, as --config's)."""
    value = data.pop("include", None)
    where = str(p)
    for text in overrides:
        parts, v = parse_override(text)
        if parts == ["include"]:
            value, where = v, "--set"
    if value is None:
        return []
    names = value if isinstance(value, list) else [value]
    if not names or not all(isinstance(n, str) and n for n in names):
        raise ConfigError(f"config error: {where}: include: got {_format_value(value)}, expected a file name "
                          "or a list of them (config fragments, e.g. from pendctl identify --write)")
    base = Path.cwd() if where == "--set" else p.parent
    return [q if q.is_absolute() else base / q for q in (Path(n).expanduser() for n in names)]


def _absolute_includes(data: dict[str, Any], folder: Path) -> None:
    """A base's ``include:`` names, made absolute from the base's own folder (the variant that
    inherits them lives elsewhere, perhaps); a value of the wrong kind is left for _includes."""
    value = data.get("include")
    names = value if isinstance(value, list) else [value]
    if value is not None and names and all(isinstance(n, str) and n for n in names):
        paths = [str(q if q.is_absolute() else folder / q) for q in (Path(n).expanduser() for n in names)]
        data["include"] = paths if isinstance(value, list) else paths[0]


def _read_chain(p: Path) -> tuple[dict[str, Any], list[Path]]:
    """``p``'s mapping laid over the base it ``extends:`` (and that base's over its own ...), and
    the bases, nearest first. A missing base, a cycle or a chain too long is one line."""
    data = _read_yaml(p)
    chain = [p]
    layers = [data]
    while "extends" in layers[-1]:
        cur = chain[-1]
        value = layers[-1].pop("extends")
        if not isinstance(value, str) or not value.strip():
            raise ConfigError(f"config error: {cur}: extends: got {_format_value(value)}, expected the "
                              "file name of a base config (relative to this file's folder)")
        q = Path(value).expanduser()
        base = q if q.is_absolute() else cur.parent / q
        if not os.path.lexists(base):
            raise ConfigError(f"config error: {cur}: extends: {base}: no such file, expected a base config")
        seen = next((c for c in chain if os.path.realpath(c) == os.path.realpath(base)), None)
        if seen is not None:
            raise ConfigError(f"config error: {cur}: extends: {base}: a cycle ({seen} is already in the "
                              f"chain {' -> '.join(map(str, chain))}), expected a base that does not "
                              "extend this file")
        if len(chain) > MAX_EXTENDS:
            raise ConfigError(f"config error: {cur}: extends: {base}: a chain of more than {MAX_EXTENDS} "
                              f"bases from {p}, expected a few")
        layer = _read_yaml(base)
        _absolute_includes(layer, base.parent)
        chain.append(base)
        layers.append(layer)
    merged = layers[-1]
    for layer in reversed(layers[:-1]):
        _merge(merged, layer)
    return merged, chain[1:]


def load_config(path: str | os.PathLike[str], overrides: list[str] | None = None) -> LoadedConfig:
    """Read, lay the file on its base, lay the included fragments on, override and validate;
    raises :class:`ConfigError` with one line a problem.

    ``extends: FILE`` at the top level makes this file a variant of a base config (relative to
    this file's folder): the base is loaded first (with its own ``extends:``, a chain without
    cycles) and this file's keys are laid over it, mappings merged key by key, lists and
    scalars replaced. ``include: FILE`` (or a list) at the top level then lays config fragments
    over the result, in order: a fragment's keys win over the file's (it holds measured values,
    e.g. those `pendctl identify --write` fitted), ``--set`` wins over both. Paths are relative
    to the config's folder (``--set include=FILE``: to the folder the command runs in; a base's
    includes: to the base's folder); a fragment includes and extends nothing further. Paths
    inside the config (e.g. sensors.calibration_file) are relative to the file given, whichever
    file of the chain sets them; an error line names the file given.
    """
    p = Path(path)
    overrides = list(overrides or [])
    for text in overrides:
        if parse_override(text)[0] == ["extends"]:
            raise ConfigError("config error: --set extends: a base config is named in the file "
                              "(extends: FILE at its top level), expected a key to set")
    data, bases = _read_chain(p)
    included: dict[str, set[str]] = {}
    for inc in _includes(data, p, overrides):
        if not os.path.lexists(inc):
            raise ConfigError(f"config error: {p}: include: {inc}: no such file, expected a config "
                              "fragment (e.g. from pendctl identify --write)")
        frag = _read_yaml(inc)
        for key, verb in (("include", "includes another"), ("extends", "extends a base")):
            if key in frag:
                raise ConfigError(f"config error: {inc}: {key}: a fragment included by {p} {verb}, "
                                  "expected values only")
        _merge(data, frag)
        included[str(inc)] = _leaves(frag)
    touched = apply_overrides(data, [o for o in overrides if parse_override(o)[0] != ["include"]])
    try:
        cfg = Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_error_lines(exc, str(p), touched, included)) from None
    return LoadedConfig(cfg, p.resolve(), overrides, [str(i) for i in included], [str(b) for b in bases])


class LoadedConfig:
    """A validated config with where it came from (for status and calibration paths)."""

    __slots__ = ("bases", "config", "includes", "overrides", "path")

    def __init__(self, config: Config, path: Path, overrides: list[str], includes: list[str] | None = None,
                 bases: list[str] | None = None):
        self.config = config
        self.path = path
        self.overrides = overrides
        self.includes = includes or []  # the fragments laid over the file (include:)
        self.bases = bases or []  # the configs the file extends, nearest first (extends:)

    def resolve(self, relative: str) -> Path:
        """Paths inside a config are relative to the config file's folder."""
        p = Path(relative).expanduser()
        return p if p.is_absolute() else self.path.parent / p

    def overridden(self) -> set[str]:
        """The dotted keys ``--set`` wrote."""
        return {".".join(parse_override(o)[0]) for o in self.overrides}

    def source(self, *keys: str) -> str:
        """Who to blame in an error line about ``keys``: ``--set`` if it wrote one, else the file."""
        touched = self.overridden()
        return "--set" if any(_blamed(k, touched) for k in keys) else str(self.path)
