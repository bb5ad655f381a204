import pytest

from bevkit.stores.io import TMP_PREFIX, atomic_file, atomic_write_bytes


def test_atomic_file_replaces_on_success_and_keeps_the_old_file_otherwise(tmp_path):
    path = tmp_path / "a" / "table.json"
    atomic_write_bytes(path, b"old")
    with pytest.raises(RuntimeError):
        with atomic_file(path) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("killed mid-write")
    assert path.read_bytes() == b"old"
    with atomic_file(path):
        pass  # nothing written: nothing replaced
    assert path.read_bytes() == b"old"
    with atomic_file(path) as tmp:
        assert tmp.name.startswith(TMP_PREFIX) and tmp.suffix != ".json"  # a *.json glob never sees it
        tmp.write_bytes(b"new")
    assert path.read_bytes() == b"new"
    with atomic_file(tmp_path / "v.mp4", keep_suffix=True) as tmp:
        assert tmp.suffix == ".mp4"
    assert sorted(p.name for p in path.parent.iterdir()) == ["table.json"]
