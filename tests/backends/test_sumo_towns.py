"""The town cache: corrupt cached networks are found, rebuilt once, and reported if that fails;
SUMO's programs are found one way. Real netgenerate and libsumo throughout."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from bevkit.backends.sumo import towns
from bevkit.backends.sumo.tools import MissingTool, sumo_tool
from bevkit.backends.sumo.towns import TownCacheError, build_town, checksum_path, parse_town
from bevkit.cli import main

GRID = parse_town("grid")


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    """A town cache of this test's own: the session's nets stay intact for the other tests."""
    monkeypatch.setenv("BEVKIT_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache" / "towns"


def _edit_light_states(net: Path) -> None:
    """Still well-formed XML, and readable by sumolib, but libsumo refuses to load it."""
    text = re.sub(r'state="([GgyrRs]+)"', lambda m: 'state="' + "Q" * len(m[1]) + '"', net.read_text(), count=1)
    net.write_text(text)


def test_a_built_net_has_its_checksum_beside_it(cache):
    net = build_town(GRID)
    assert checksum_path(net).read_text().strip() == towns.hashlib.sha256(net.read_bytes()).hexdigest()


@pytest.mark.parametrize("corrupt", ["truncate", "edit"])
def test_a_corrupt_cached_net_is_rebuilt_to_the_same_bytes(cache, corrupt):
    net = build_town(GRID)
    good = net.read_bytes()
    if corrupt == "truncate":
        net.write_bytes(good[: len(good) // 2])
    else:
        _edit_light_states(net)
    assert build_town(GRID) == net
    assert net.read_bytes() == good


def test_a_net_cached_without_a_checksum_is_parse_checked(cache):
    net = build_town(GRID)
    good = net.read_bytes()
    checksum_path(net).unlink()
    towns._CHECKED.clear()
    assert build_town(GRID) == net and checksum_path(net).exists()  # intact: adopted as it is
    checksum_path(net).unlink()
    net.write_bytes(good[:-200])  # truncated: not XML any more
    assert build_town(GRID) == net and net.read_bytes() == good


def test_a_net_still_unreadable_after_its_rebuild_is_one_error_naming_the_file(cache, tmp_path, monkeypatch,
                                                                               capsys):
    net = build_town(GRID)
    real = towns._generate

    def generate_then_truncate(spec, directory, path):  # netgenerate runs; the disk loses its output
        real(spec, directory, path)
        path.write_bytes(path.read_bytes()[:1000])

    net.write_bytes(b"<net")
    monkeypatch.setattr(towns, "_generate", generate_then_truncate)
    with pytest.raises(TownCacheError, match=re.escape(str(net))):
        build_town(GRID)
    ds = tmp_path / "ds"
    assert main(["collect", str(ds), "--routes", "1", "--route-length", "100", "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(net) in err and "Traceback" not in err, err
    assert not (ds / "manifest.json").exists()  # planning failed before the stage was recorded


def test_collect_rebuilds_a_truncated_cached_net(cache, tmp_path, capsys):
    net = build_town(GRID)
    net.write_bytes(net.read_bytes()[:80000])
    assert main(["collect", str(tmp_path / "ds"), "--routes", "1", "--route-length", "100", "--quiet"]) == 0
    assert "kept 1" in capsys.readouterr().out


def test_sumo_programs_are_found_without_path(monkeypatch):
    monkeypatch.setenv("PATH", "")
    monkeypatch.delenv("SUMO_HOME", raising=False)
    for name in ("netgenerate", "netconvert", "sumo"):
        assert Path(sumo_tool(name)).is_file()
    with pytest.raises(MissingTool, match="nosuchtool"):
        sumo_tool("nosuchtool")
