"""occgen.inputs.rle against pycocotools, on real COCO annotations and on random masks."""

import json

import numpy as np
import pytest
from pycocotools import mask as mask_utils

from occgen.inputs import rle
from occgen.inputs.coco import BadMask, decode_mask

from conftest import COCO_TINY, _rle_uncompressed


def _placed(mask, x, y, shape):
    full = np.zeros(shape, np.uint8)
    full[y:y + mask.shape[0], x:x + mask.shape[1]] = mask
    return full


def _is_tight(mask):
    return mask[0].any() and mask[-1].any() and mask[:, 0].any() and mask[:, -1].any()


def test_every_coco_tiny_instance_decodes_as_pycocotools_does():
    coco = json.loads((COCO_TINY / "annotations.json").read_text())
    images = {i["id"]: i for i in coco["images"]}
    checked = 0
    for ann in coco["annotations"]:
        img = images[ann["image_id"]]
        h, w, seg = img["height"], img["width"], ann["segmentation"]
        if isinstance(seg, list):
            reference = mask_utils.decode(mask_utils.merge(mask_utils.frPyObjects(seg, h, w)))
        else:
            reference = mask_utils.decode(mask_utils.frPyObjects(seg, h, w) if isinstance(seg["counts"], list) else seg)
        mask, x, y = decode_mask(seg, h, w)
        assert _is_tight(mask)
        assert np.array_equal(_placed(mask, x, y, (h, w)), reference), ann["id"]
        checked += 1
    assert checked > 400


@pytest.mark.parametrize("seed", range(6))
def test_random_masks_round_trip_through_compressed_and_plain_runs(seed):
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(1, 40)), int(rng.integers(1, 40))
    full = (rng.random((h, w)) < rng.uniform(0.05, 0.95)).astype(np.uint8)
    if seed % 3 == 0:
        full[:, int(rng.integers(0, w))] = 1  # a whole column: runs that wrap into the next one
    if seed % 3 == 1:
        full[0, 0] = 1  # the first run of 0s is empty
    if not full.any():
        full[h // 2, w // 2] = 1
    encoded = mask_utils.encode(np.asfortranarray(full))
    runs = rle.counts_from_string(encoded["counts"])
    assert runs.tolist() == _rle_uncompressed(full)["counts"]  # counted one pixel at a time
    mask, x, y = rle.decode_window(runs, h, w)
    assert _is_tight(mask)
    assert np.array_equal(_placed(mask, x, y, (h, w)), full)


def test_bad_runs_are_refused_with_reasons():
    with pytest.raises(rle.BadRle, match="covers 5 pixels"):
        rle.decode_window([2, 3], 2, 2)
    with pytest.raises(rle.BadRle, match="empty"):
        rle.decode_window([4], 2, 2)
    with pytest.raises(rle.BadRle, match="negative"):
        rle.decode_window([5, -1], 2, 2)
    with pytest.raises(rle.BadRle, match="alphabet"):
        rle.counts_from_string("ab~~")
    with pytest.raises(rle.BadRle, match="inside a count"):
        rle.counts_from_string("0P")  # 'P' = 48 + 0x20: a group that promises another one
    with pytest.raises(BadMask, match="covers"):
        decode_mask({"size": [4, 4], "counts": "52"}, 4, 4)
