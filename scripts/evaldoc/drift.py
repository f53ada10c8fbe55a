"""The drift check: the default run again on a few of the pairs, whose per-pair figures must be the
stored run's."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .runs import made_on, model_free, model_hashes
from .settings import CHEAP_PAIRS, DEFAULT_RUN, demo_command, eval_command, occgen


def cheap(work: Path, results: dict, pairs: Path, images: Path, make_demo: bool = True) -> tuple[list[str], str]:
    """The default demo again (``make_demo``; else the one already in ``work``), then eval on 40
    of the pairs: their per-pair figures must be the stored run's (the probes of a pair do not
    depend on the subset).

    Returns the columns that differ, and a note.  A moves or way-out column may not differ at
    all, a distance or travel column by no more than 1e-4 (relative, and absolute near 0: the
    views are embedded in other batches than in the whole run, which moves float32 results by
    about 1e-6).  The demo's models must be the documented run's bit for bit where they were
    trained on the same kind of CPU with the same threads (a training reproduces there, see
    docs/eval.md); on another kind the columns of the methods that use the APDC or the MR are left
    out, and the note says so."""
    import pyarrow.parquet as pq

    entry = results["runs"][DEFAULT_RUN]
    stored = entry["check"]
    demo, report = work / DEFAULT_RUN, work / DEFAULT_RUN / "fold10-cheap"
    if make_demo:
        occgen(*demo_command(DEFAULT_RUN, demo))
    occgen(*eval_command(DEFAULT_RUN, demo, report, pairs, images, "--max-pairs", str(CHEAP_PAIRS)))
    table = pq.read_table(report / "pairs.parquet").to_pandas()
    if list(table["pair"]) != stored["pair"]:
        return [f"the subset's pairs differ: {list(table['pair'])[:5]}... against {stored['pair'][:5]}..."], ""
    same_models = model_hashes(demo) == entry.get("models_sha256")
    here, there = made_on(demo), entry.get("models_made_on")
    differ, note = [], ""
    if not same_models and here == there:
        differ.append(f"the models' weights, trained on the documented run's kind of CPU ({here['cpu']}, "
                      f"{here['threads']} threads), where they must be the same bits")
    elif not same_models:
        note = (f"the models were trained on {here['cpu']} with {here['threads']} threads, the documented run's on "
                f"{(there or {}).get('cpu')} with {(there or {}).get('threads')}: their weights differ in the last "
                "bits, so only the columns computed without them were compared")
    for column, want in stored.items():
        if column == "pair" or not (same_models or model_free(column)):
            continue
        got = table[column].to_numpy()
        want = np.asarray(want, dtype=got.dtype)
        same = np.array_equal(got, want) if got.dtype.kind in "OUSib" else \
            np.allclose(got, want, rtol=1e-4, atol=1e-4, equal_nan=True)
        if not same:
            differ.append(column)
    return differ, note
