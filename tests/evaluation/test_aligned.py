"""The protocol's faces aligned once: the cache by fingerprint, the workers, and the APDC's wrong
calls by kind."""

import shutil

import numpy as np
import pytest

from occgen.evaluation import aligned, direction
from occgen.evaluation.protocols import read_lfw, write_lfw_pairs
from occgen.sim import moves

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


def test_wrong_calls_by_kind_on_axis_and_diagonal_moves():
    axis = moves.AXIS
    names = list(axis.names)
    left, right, up, down = (names.index(n) for n in ("left", "right", "up", "down"))
    assert direction.kind_of(left, left, axis.vectors) is None
    assert direction.kind_of(left, 0, axis.vectors) == "none_for_a_move"
    assert direction.kind_of(0, up, axis.vectors) == "move_for_none"
    assert direction.kind_of(left, right, axis.vectors) == "opposite_side"
    assert direction.kind_of(up, down, axis.vectors) == "opposite_side"
    assert direction.kind_of(left, down, axis.vectors) == "other_axis"
    labels = np.array([left, left, left, right, up, 0, 0])
    chosen = np.array([left, right, down, right, 0, 0, left])
    got = direction.from_confusion(direction.confusion(labels, chosen, len(axis)), axis)
    assert got["calls"] == 7 and got["wrong"] == 4 and got["accuracy"] == pytest.approx(3 / 7)
    assert got["wrong_by_kind"] == {"none_for_a_move": 1, "move_for_none": 1, "opposite_side": 1, "other_axis": 1}
    assert got["by_way_out"]["left"] == pytest.approx(1 / 3) and got["by_way_out"]["down"] is None
    diagonal = moves.move_set("diagonal")
    d = list(diagonal.names)
    assert direction.kind_of(d.index("up-left"), d.index("down-right"), diagonal.vectors) == "opposite_side"
    assert direction.kind_of(d.index("up-left"), d.index("up"), diagonal.vectors) == "other_axis"
    # the checkpoint's validation confusion gives the same figures; a matrix of another shape none
    assert direction.validation({"confusion": direction.confusion(labels, chosen, len(axis)).tolist()}, axis) == got
    assert direction.validation({"confusion": [[1]]}, axis) is None and direction.validation(None, axis) is None
