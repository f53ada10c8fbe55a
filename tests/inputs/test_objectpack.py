"""The object pack that compose's workers read objects from instead of holding every object."""

import errno
import pickle

import pytest

from occgen import formats, storage
from occgen.inputs.objectpack import ObjectPack, PackError, write_pack
from occgen.inputs.objects import load_objects

from conftest import compose_sample

FINGERPRINT = bytes(range(32))


def test_pack_round_trip_and_pickle(tmp_path):
    blobs = [b"", b"a", b"\x00" * 1000, bytes(range(256)) * 3]
    path = write_pack(tmp_path / "x.pack", FINGERPRINT, len(blobs), iter(blobs))
    pack = ObjectPack(path)
    assert len(pack) == 4 and pack.fingerprint == FINGERPRINT
    assert [pack[j] for j in range(4)] == blobs
    again = pickle.loads(pickle.dumps(pack))
    assert len(pickle.dumps(pack)) < 300  # the path travels, not the data
    assert [again[j] for j in range(4)] == blobs
    with pytest.raises(IndexError):
        pack[4]


def test_broken_packs_are_refused(tmp_path):
    path = write_pack(tmp_path / "x.pack", FINGERPRINT, 2, [b"abc", b"defg"])
    data = path.read_bytes()
    (tmp_path / "short.pack").write_bytes(data[:-1])
    with pytest.raises(PackError, match="does not match"):
        ObjectPack(tmp_path / "short.pack")
    (tmp_path / "magic.pack").write_bytes(b"NOTAPACK" + data[8:])
    with pytest.raises(PackError, match="bad magic"):
        ObjectPack(tmp_path / "magic.pack")
    with pytest.raises(PackError, match="no such"):
        ObjectPack(tmp_path / "missing.pack")
    with pytest.raises(ValueError, match="announced"):
        write_pack(tmp_path / "y.pack", FINGERPRINT, 3, [b"a"])
    assert not (tmp_path / "y.pack").exists() and not list(tmp_path.glob("y.pack.tmp-*"))


def test_a_full_disk_names_the_pack_and_leaves_nothing(tmp_path):
    def blobs():
        yield b"abc"
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(storage.WriteFailed, match="cannot write .*x.pack: No space left on device"):
        write_pack(tmp_path / "x.pack", FINGERPRINT, 2, blobs())
    assert list(tmp_path.iterdir()) == []


def test_bank_serves_the_objects_tables_bytes(tmp_path, sample_objects):
    bank = load_objects(str(sample_objects), "train")
    cache = tmp_path / "cache"
    path = bank.open_pack(cache)
    assert path == bank.pack_path(cache) and path.parent == cache  # made in the cache, not the objects folder
    table = formats.read_table(sample_objects, columns=["object_id", "split", "image"]).to_pylist()
    expected = {r["object_id"]: r["image"]["bytes"] for r in table if r["split"] == "train"}
    assert len(bank) == len(expected) > 10
    assert all(bank.png(j) == expected[oid] for j, oid in enumerate(bank.ids))
    assert len(pickle.dumps(bank)) < 20 * len(bank) + 2000  # ids and categories, no pixels
    # a second open reuses the pack; other objects get a pack of their own, named by what they hold
    before = path.stat().st_mtime_ns
    assert load_objects(str(sample_objects), "train").open_pack(cache) == path
    assert path.stat().st_mtime_ns == before
    stale = load_objects(str(sample_objects), "train")
    stale.fingerprint = bytes(32)
    assert stale.open_pack(cache) != path and ObjectPack(stale.pack_path(cache)).fingerprint == bytes(32)
    assert ObjectPack(path).fingerprint == bank.fingerprint
    val = load_objects(str(sample_objects), "val") if "val" in {r["split"] for r in table} else None
    assert val is None or val.pack_path(cache) != path


def test_compose_leaves_no_pack_behind(tmp_path, sample_objects):
    out = tmp_path / "scenes"
    before = sorted(p.name for p in sample_objects.iterdir())
    compose_sample(sample_objects, out, num=20, seed=1, samples_per_shard=10)
    assert sorted(p.name for p in out.iterdir()) == [".huggingface.yaml", ".occgen.lock", "_README.md", "_manifest.json",
                                                     "part-00000.parquet", "part-00001.parquet"]
    assert sorted(p.name for p in sample_objects.iterdir()) == before  # the objects folder is only read
    # the pack stays in the cache, made once: a later run reuses it
    pack = load_objects(str(sample_objects), "train").pack_path()
    stamp = pack.stat().st_mtime_ns
    compose_sample(sample_objects, tmp_path / "again", num=20, seed=2, samples_per_shard=10)
    assert pack.stat().st_mtime_ns == stamp
    assert formats.verify(sample_objects) == []


def test_a_cache_that_cannot_be_written_is_named(tmp_path, sample_objects):
    (tmp_path / "cache").write_text("a file, not a folder")
    bank = load_objects(str(sample_objects), "train")
    with pytest.raises(storage.WriteFailed, match="cannot write"):
        bank.open_pack(tmp_path / "cache")


def test_a_planted_pack_with_the_right_header_and_permuted_objects_is_made_again(tmp_path, sample_objects):
    """A cache folder may be shared: a pack there is checked against its maker's digest on open."""
    import struct
    import warnings

    from occgen.core.errors import OccgenWarning
    from occgen.inputs.objectpack import _HEADER

    bank = load_objects(str(sample_objects), "train")
    cache = tmp_path / "cache"
    path = bank.open_pack(cache)
    good = [bank.png(j) for j in range(len(bank))]
    pack = ObjectPack(path)
    header = path.read_bytes()[:_HEADER.size]
    blobs = good[1:] + good[:1]  # the same objects, permuted
    write_pack(tmp_path / "planted.pack", bank.fingerprint, len(blobs), iter(blobs))
    planted = bytearray((tmp_path / "planted.pack").read_bytes())
    planted[:_HEADER.size] = header  # the genuine header, digest and all
    path.write_bytes(bytes(planted))
    assert struct.unpack_from("<Q", planted, 48)[0] == len(pack)
    with pytest.raises(PackError, match="does not match the digest"):
        ObjectPack(path).verify()
    again = load_objects(str(sample_objects), "train")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert again.open_pack(cache) == path
    assert any(issubclass(w.category, OccgenWarning) and "making the object pack again" in str(w.message)
               for w in caught)
    assert [again.png(j) for j in range(len(again))] == good


def test_a_worker_opening_the_pack_its_planner_checked_does_not_read_it_again(tmp_path, sample_objects, monkeypatch):
    """A run checks its pack once per node: a copy of the bank (a worker's) that opens the same file
    skips the check; one that finds the file written since checks it, and makes it again."""
    import warnings

    from occgen.inputs.objectpack import _HEADER

    bank = load_objects(str(sample_objects), "train")
    cache = tmp_path / "cache"
    path = bank.open_pack(cache)
    good = [bank.png(j) for j in range(len(bank))]
    checks = []
    real = ObjectPack.verify
    monkeypatch.setattr(ObjectPack, "verify", lambda self: (checks.append(self.path), real(self))[1])
    worker = pickle.loads(pickle.dumps(bank))
    assert worker.pack is None and worker.png(0) == good[0]
    assert checks == []  # the planner's check holds for the file it checked

    # the same file, written in place since (its objects permuted under the genuine header)
    blobs = good[1:] + good[:1]
    write_pack(tmp_path / "planted.pack", bank.fingerprint, len(blobs), iter(blobs))
    planted = bytearray((tmp_path / "planted.pack").read_bytes())
    planted[:_HEADER.size] = path.read_bytes()[:_HEADER.size]
    with open(path, "r+b") as f:
        f.write(planted)
    late = pickle.loads(pickle.dumps(bank))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert late.png(0) == good[0]
    assert checks == [path] and any("making the object pack again" in str(w.message) for w in caught)
    assert [late.png(j) for j in range(len(late))] == good
