"""The protocol's faces aligned once: the cache by fingerprint, the workers."""

import shutil

import numpy as np
import pytest

from occgen.evaluation import aligned
from occgen.evaluation.protocols import read_lfw, write_lfw_pairs

from conftest import LFW


@pytest.fixture()
def lfw_pairs(tmp_path):
    pytest.importorskip("dlib")
    images = tmp_path / "lfw"
    for person in ("George_W_Bush", "Tony_Blair"):
        shutil.copytree(LFW / person, images / person)
    path = tmp_path / "pairs.txt"
    write_lfw_pairs(str(path), str(images), ["George_W_Bush", "Tony_Blair"])
    return read_lfw(str(path), str(images)), images


def test_faces_are_aligned_once_and_read_back_from_the_cache(tmp_path, lfw_pairs):
    pairs, images = lfw_pairs
    cache = tmp_path / "cache"
    unique = {f.key for p in pairs for f in (p.first, p.second)}
    faces, how, counts, kept = aligned.align_faces(pairs, False, cache_dir=cache)
    assert kept == {"reused": 0, "aligned": len(unique)} and sum(counts.values()) == len(unique)
    again, how_again, counts_again, kept_again = aligned.align_faces(pairs, False, cache_dir=cache)
    assert kept_again == {"reused": len(unique), "aligned": 0}
    assert how_again == how and counts_again == counts
    assert all(np.array_equal(faces[k], again[k]) for k in unique if faces[k] is not None)
    # two workers make the same crops, counted in the same order
    fresh, how_fresh, counts_fresh, _ = aligned.align_faces(pairs, False, workers=2, cache_dir=None)
    assert how_fresh == how and list(counts_fresh.items()) == list(counts.items())
    assert all(np.array_equal(faces[k], fresh[k]) for k in unique if faces[k] is not None)
    # an entry is the photo's bytes: a changed photo is aligned again, a damaged entry too
    key = next(iter(sorted(unique)))
    photo = images / key
    entry = aligned.FaceCache(cache)._path(aligned.fingerprint(photo.read_bytes(), False))
    entry.write_bytes(b"not an npz")
    _, _, _, kept_damaged = aligned.align_faces(pairs, False, cache_dir=cache)
    assert kept_damaged == {"reused": len(unique) - 1, "aligned": 1}
    flipped = np.ascontiguousarray(faces[key][:, ::-1])  # a different photo under the same name
    import cv2

    photo.write_bytes(cv2.imencode(".png", cv2.resize(flipped, (250, 250)))[1].tobytes())
    _, _, _, kept_changed = aligned.align_faces(pairs, False, cache_dir=cache)
    assert kept_changed["aligned"] == 1
    # the centre fallback is part of the key: the same photos with it are aligned again
    assert aligned.align_faces(pairs, True, cache_dir=cache)[3]["reused"] == 0


def test_a_missing_photo_is_counted_and_not_kept(tmp_path, lfw_pairs):
    pairs, images = lfw_pairs
    missing = pairs[0].first.key
    (images / missing).unlink()
    cache = tmp_path / "cache"
    faces, how, counts, _ = aligned.align_faces(pairs, False, cache_dir=cache)
    assert faces[missing] is None and how[missing] == "unreadable" and counts["unreadable"] == 1
    kept = aligned.align_faces(pairs, False, cache_dir=cache)[3]
    assert kept["aligned"] == 1  # looked for again, as it may be back


def test_a_cache_that_cannot_be_written_does_not_stop_the_run(tmp_path, lfw_pairs):
    pairs, _ = lfw_pairs
    blocked = tmp_path / "blocked"
    blocked.write_text("a file where the cache folder would be")
    faces, _, _, kept = aligned.align_faces(pairs, False, cache_dir=blocked)
    assert kept["reused"] == 0 and any(f is not None for f in faces.values())
