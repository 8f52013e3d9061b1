"""Config variants inherit: ``extends: FILE`` lays a variant's keys over its base config.

Each shipped variant must equal its base, as loaded, in every key but exactly the keys it
names (each of which differs: a variant says only what it changes), and still pass
check-config. The loader's rules: mappings merge, lists and scalars replace, a chain works,
a cycle or a missing base is one line naming the files (exit 2).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pendctl.config import load_config
from pendctl.config.loader import _read_yaml
from pendctl.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "config"
VARIANTS = ["long-pendulum.yaml", "bridge.yaml", "hil.yaml"]


def leaves(tree, prefix: str = "") -> dict[str, object]:
    """Dotted key -> value for every leaf of a mapping tree (a list is one leaf, as it replaces)."""
    out: dict[str, object] = {}
    for k, v in tree.items():
        if isinstance(v, dict) and v:
            out.update(leaves(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def dumped(path: Path) -> dict[str, object]:
    return leaves(load_config(path).config.model_dump())


@pytest.mark.parametrize("name", VARIANTS)
def test_a_variant_is_its_base_but_exactly_the_keys_it_names(name):
    path = CONFIGS / name
    raw = _read_yaml(path)
    base = CONFIGS / raw.pop("extends")
    named = set(leaves(raw))
    assert named and len(path.read_text().splitlines()) < 60, "a variant is a few lines"
    mine, theirs = dumped(path), dumped(base)
    assert set(mine) == set(theirs)
    differ = {k for k in mine if mine[k] != theirs[k]}
    assert differ == named, (f"differs but not named: {sorted(differ - named)}; "
                             f"named but equal to the base's: {sorted(named - differ)}")


@pytest.mark.parametrize("name", VARIANTS)
def test_the_shipped_variants_are_what_they_were_as_whole_files(name):
    """The values before issue 19 made them variants, checked key by key where they matter."""
    c = load_config(CONFIGS / name).config
    assert load_config(CONFIGS / name).bases[-1].endswith("pendulum.yaml")
    if name == "long-pendulum.yaml":
        assert c.plant.L == 0.36
    else:
        p = c.backend.pcl812
        assert (c.backend.kind, p.transport, p.device, p.baudrate) == ("pcl812", "serial", "/dev/ttyUSB0",
                                                                       921600)
    if name == "hil.yaml":
        assert c.backend.pcl812.link_timeout_s == 0.05 and c.limits.max_latency_ms == 150.0
        assert c.limits.max_corrupt_frames == 3 and c.daemon.free_run is False
        assert c.daemon.socket == "/tmp/pendctl-hil/pendctl.sock"
        assert c.daemon.flight_recorder_dir == "/tmp/pendctl-hil"
    assert c.controller.output_limit is None and c.controller.lqr.targets is None


def pendctl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pendctl", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


@pytest.mark.parametrize("name", VARIANTS)
def test_check_config_passes_for_each_variant(tmp_path, name):
    # hil.yaml's socket folder (/tmp/pendctl-hil) need not exist here: this user's folders instead
    out = pendctl("check-config", "--config", f"config/{name}", "--set",
                  f"daemon.socket={tmp_path / 'd.sock'}", "--set", f"daemon.flight_recorder_dir={tmp_path}")
    assert out.returncode == 0, out.stderr
    assert "config ok" in out.stdout


# ---------------------------------------------------------------------- the loader's rules
def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_a_variant_lays_its_keys_over_the_base_and_set_wins_over_both(tmp_path):
    base = CONFIGS / "pendulum.yaml"
    v = write(tmp_path / "v.yaml", f"extends: {base}\nplant:\n  L: 0.3\ncontroller:\n  rate_hz: 250.0\n")
    c = load_config(v, ["controller.rate_hz=300"]).config
    ref = load_config(base).config
    assert (c.plant.L, c.controller.rate_hz, c.plant.m1) == (0.3, 300.0, ref.plant.m1)
    assert c.plant.friction == ref.plant.friction  # plant: merged key by key, not replaced


def test_lists_replace_and_a_chain_of_bases_works(tmp_path):
    (tmp_path / "sub").mkdir()
    write(tmp_path / "sub" / "a.yaml", f"extends: {CONFIGS / 'pendulum.yaml'}\n"
          "controller:\n  lqr:\n    state_max: [0.1, 0.5, 0.02, 1.5, 2.0e5]\n")
    write(tmp_path / "b.yaml", "extends: sub/a.yaml\nplant:\n  L: 0.3\n")  # relative to b's folder
    c = write(tmp_path / "c.yaml",
              "extends: b.yaml\ncontroller:\n  lqr:\n    state_max: [0.1, 0.4, 0.016, 1.2, 1.6e5]\n")
    lc = load_config(c)
    assert lc.config.controller.lqr.state_max == [0.1, 0.4, 0.016, 1.2, 1.6e5]
    assert lc.config.plant.L == 0.3
    assert [Path(b).name for b in lc.bases] == ["b.yaml", "a.yaml", "pendulum.yaml"]


def test_a_base_includes_from_its_own_folder_and_a_variant_inherits_them(tmp_path):
    (tmp_path / "base").mkdir()
    write(tmp_path / "base" / "frag.yaml", "plant:\n  K: 1.2e5\n")
    write(tmp_path / "base" / "b.yaml", (CONFIGS / "pendulum.yaml").read_text() + "\ninclude: frag.yaml\n")
    v = write(tmp_path / "v.yaml", "extends: base/b.yaml\nplant:\n  K: 1.0e5\n  L: 0.3\n")
    c = load_config(v).config
    assert (c.plant.K, c.plant.L) == (1.2e5, 0.3)  # the fragment wins over the variant, as over a file


def one_line(excinfo) -> str:
    text = str(excinfo.value)
    assert "\n" not in text
    return text


def test_a_missing_base_is_one_line_naming_it(tmp_path):
    v = write(tmp_path / "v.yaml", "extends: nothere.yaml\nplant:\n  L: 0.3\n")
    with pytest.raises(ConfigError) as e:
        load_config(v)
    assert one_line(e) == (f"config error: {v}: extends: {tmp_path / 'nothere.yaml'}: no such file, "
                           "expected a base config")


def test_a_cycle_is_one_line_naming_both_files(tmp_path):
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    write(a, "extends: b.yaml\n")
    write(b, "extends: a.yaml\n")
    with pytest.raises(ConfigError) as e:
        load_config(a)
    line = one_line(e)
    assert line.startswith(f"config error: {b}: extends: {a}: a cycle") and str(b) in line
    write(a, "extends: a.yaml\n")
    with pytest.raises(ConfigError, match="a cycle"):
        load_config(a)


@pytest.mark.parametrize("value", ["''", "[a.yaml, b.yaml]", "3", "null"])
def test_extends_takes_one_file_name(tmp_path, value):
    v = write(tmp_path / "v.yaml", f"extends: {value}\n")
    with pytest.raises(ConfigError, match=r"extends: got .*expected the file name of a base config"):
        load_config(v)


def test_a_chain_is_bounded(tmp_path):
    write(tmp_path / "c0.yaml", (CONFIGS / "pendulum.yaml").read_text())
    for i in range(1, 12):
        write(tmp_path / f"c{i}.yaml", f"extends: c{i - 1}.yaml\n")
    assert load_config(tmp_path / "c8.yaml").config.plant.L == 0.18
    with pytest.raises(ConfigError, match="a chain of more than 8 bases"):
        load_config(tmp_path / "c11.yaml")


def test_a_fragment_extends_nothing_and_set_cannot_name_a_base(tmp_path):
    write(tmp_path / "f.yaml", "extends: x.yaml\nplant:\n  L: 0.3\n")
    v = write(tmp_path / "v.yaml", f"extends: {CONFIGS / 'pendulum.yaml'}\ninclude: f.yaml\n")
    with pytest.raises(ConfigError, match=r"extends: a fragment included by .* extends a base"):
        load_config(v)
    with pytest.raises(ConfigError, match="--set extends"):
        load_config(CONFIGS / "pendulum.yaml", ["extends=long-pendulum.yaml"])


def test_the_cli_exits_2_with_the_line(tmp_path):
    v = write(tmp_path / "v.yaml", "extends: nothere.yaml\n")
    out = pendctl("check-config", "--config", str(v))
    assert out.returncode == 2
    missing = tmp_path / "nothere.yaml"
    assert out.stderr.strip().splitlines()[-1] == (f"config error: {v}: extends: {missing}: "
                                                   "no such file, expected a base config")
