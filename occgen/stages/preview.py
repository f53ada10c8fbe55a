"""Contact sheets of scenes or pairs folders: what people look at before they trust a dataset."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .. import formats, storage
from ..core import imageio
from ..core.config import Config, setting
from ..core.errors import InputError
from ..runtime import output
from ..runtime.stage import Stage
from ..sim import moves

#: the caption of each label (the labels of every move set: axis labels are the diagonal set's first)
_ARROWS = {1: "<- move left", 2: "move right ->", 3: "^ move up", 4: "v move down", 0: "no move",
           **{m.label: f"move {m.name}" for m in moves.ALL.moves[5:]}}
COLOURS = {0: (90, 90, 90), 1: (200, 60, 40), 2: (40, 110, 210), 3: (40, 150, 60), 4: (160, 60, 170),
           5: (190, 120, 20), 6: (20, 150, 150), 7: (120, 90, 40), 8: (200, 60, 130)}


def caption(tile: np.ndarray, lines: list[str], colour) -> np.ndarray:
    bar = np.full((14 * len(lines) + 4, tile.shape[1], 3), 255, np.uint8)
    for k, text in enumerate(lines):
        cv2.putText(bar, text, (3, 13 + 14 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.36,
                    colour if k == 0 else (30, 30, 30), 1, cv2.LINE_AA)
    return np.vstack([tile, bar])


def _tile(row: dict, table: str, scale: int) -> np.ndarray:
    label = int(row["label"])
    image = imageio.decode_rgb(row["image"]["bytes"])
    size = (image.shape[1] * scale, image.shape[0] * scale)
    big = lambda im: cv2.resize(im, size, interpolation=cv2.INTER_NEAREST)  # noqa: E731
    head = f"{moves.ALL.names[label]}: {_ARROWS[label]}"
    occ = f"{row['occlusion']:.0%}"
    if table == "pairs" and row.get("next_image") is not None:
        nxt = imageio.decode_rgb(row["next_image"]["bytes"])
        tgt = imageio.decode_rgb(row["target_image"]["bytes"])
        gap = np.full((size[1], 4, 3), 255, np.uint8)
        tile = np.hstack([big(image), gap, big(nxt), gap, big(tgt)])
        lines = [head, f"{occ}  x_t | x_t+1 | target",
                 f"trial {row['trial_distance']:.1f} / need {row['needed_distance']:.1f}  ratio {row['ratio']:.2f}"]
    else:
        tile = big(image)
        lines = [head, f"{occ} / asked {row['occlusion_target']:.0%}" if label else occ]
    return caption(tile, lines, COLOURS[label])


def contact_sheet(folder: str, n: int = 64, columns: int | None = None, scale: int = 1) -> np.ndarray:
    """An RGB contact sheet of the first ``n`` rows of a scenes or pairs folder."""
    manifest = formats.read_manifest(folder)
    table = manifest["table"]
    if table not in ("scenes", "pairs"):
        raise InputError(f"preview draws scenes or pairs folders; {folder} holds {str(table)[:60]}")
    cols = ["label", "image", "occlusion", "occlusion_target"]
    if table == "pairs":
        cols += ["next_image", "target_image", "trial_distance", "needed_distance", "ratio"]
    tiles = []
    for row in formats.iter_rows(folder, columns=cols):
        try:
            tiles.append(_tile(row, table, scale))
        except (KeyError, TypeError) as e:
            raise InputError(f"{folder}: a row that is not a {table} row ({e!r})") from None
        if len(tiles) >= n:
            break
    if not tiles:
        raise ValueError(f"{folder} has no rows to preview")
    return grid(tiles, columns or (4 if table == "pairs" else 8))


def grid(tiles: list[np.ndarray], columns: int) -> np.ndarray:
    """Tiles laid out in rows of ``columns`` on a light grey sheet."""
    h = max(t.shape[0] for t in tiles)
    w = max(t.shape[1] for t in tiles)
    rows = math.ceil(len(tiles) / columns)
    sheet = np.full((rows * (h + 6) + 6, columns * (w + 6) + 6, 3), 235, np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, columns)
        y, x = 6 + r * (h + 6), 6 + c * (w + 6)
        sheet[y:y + t.shape[0], x:x + t.shape[1]] = t
    return sheet


#: the file ``occgen preview`` writes into its output folder
SHEET = "preview.png"


def write_preview(folder: str, out: str, n: int = 64, overwrite: bool = False) -> str:
    """``occgen preview``: draw the contact sheet of ``folder`` into the folder or prefix ``out``
    as ``preview.png``, through the output shell (``out`` apart from ``folder``, its lock held
    while the sheet is written, an existing sheet replaced whole, and only with ``overwrite``; the
    folder may hold other files); returns where the sheet is."""
    output.check_apart(out, [folder])  # the sheet is written, the folder it shows never
    with output.committed_files(out, STAGE, overwrite=overwrite, alone=False, clear=False) as target:
        target.put(SHEET, sheet_png(folder, n), point=None)
    return target.where(SHEET)


@dataclass(frozen=True)
class PreviewConfig(Config):
    takes_urls = frozenset({"folder"})
    folder: str = setting(help="A scenes or pairs folder.", kind="path", metavar="DIR")
    n: int = setting(64, "Samples to show.", kind="int", min=1, max=1024)


def _run(cfg: PreviewConfig, out: str, *, overwrite: bool = False) -> dict:
    return {"sheet": write_preview(cfg.folder, out, n=cfg.n, overwrite=overwrite)}


STAGE = Stage("preview", PreviewConfig, _run, output="committed", record=SHEET)


def sheet_png(folder: str, n: int = 64) -> bytes:
    """The contact sheet of ``folder``, as PNG bytes."""
    return imageio.encode_png(contact_sheet(folder, n=n), level=6)


def write_sheet(folder: str, out: str, n: int = 64) -> str:
    """Draw the contact sheet of ``folder`` and write it at ``out`` (a path, or a URL: one object)."""
    data = sheet_png(folder, n)
    head, name = storage.split(out)
    storage.folder(head).put(name, data, point=None)  # whole or not at all, never through a symlink
    return out
