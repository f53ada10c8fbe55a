"""What both trainings share: the error, the split by person, the batches and the fit loop."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import storage
from ..core.errors import OccgenError
from ..core.splits import held_out


class TrainError(OccgenError, ValueError):
    """The training data cannot give a meaningful run."""


def check_learned(where: str, name: str, values, admits: str, good) -> None:
    """Refuse, in one line, values a model would learn from that are not data: ``good(chunk)`` says
    which of ``values`` (an array, or a memory-mapped one, read in blocks of rows) are ``admits``."""
    bad, first = 0, None
    for start in range(0, len(values), 4096):
        chunk = np.asarray(values[start:start + 4096])
        ok = np.asarray(good(chunk), bool)
        if ok.ndim > 1:
            ok = ok.reshape(len(chunk), -1).all(axis=1)
        if not ok.all():
            if first is None:
                first = start + int(np.flatnonzero(~ok)[0])
            bad += int((~ok).sum())
    if bad:
        shown = values[first]
        shown = f"{float(shown)!r}" if np.ndim(shown) == 0 else "a row of them"
        raise TrainError(f"{where}: {bad:,} of {len(values):,} rows have a {name} that is not {admits} "
                         f"(the first: row {first}, {shown}); a model would learn from numbers that are not data")


def split_identities(identities, val_fraction: float, seed: int) -> set[str]:
    """The validation identities: a seeded draw of ``val_fraction`` of the distinct people
    (:func:`occgen.core.splits.held_out`)."""
    people = sorted(set(identities))
    if len(people) < 2:
        raise TrainError(f"validation is held out by identity, and the data has only {len(people)} person")
    return held_out(people, val_fraction, seed)


def torch_or_error():
    """PyTorch, or an ImportError that says which extra installs it."""
    try:
        import torch
    except ImportError:
        raise ImportError("training needs PyTorch: pip install 'occgen[train]'") from None
    return torch


def shuffled_batches(n: int, batch_size: int, gen) -> list:
    """Row indices 0..n-1 in an order drawn from ``gen``, cut into batches."""
    torch = torch_or_error()
    perm = torch.randperm(n, generator=gen)
    return [perm[i:i + batch_size] for i in range(0, n, batch_size)]


def fused_update(placement) -> dict:
    """The optimizer's one-kernel update in mixed precision (a train mr step 12% faster here); fp32
    keeps PyTorch's default update, whose weights earlier versions gave bit for bit."""
    return {"fused": True} if placement.precision != "fp32" else {}


def fit(model, opt, step, batches, epochs: int, placement, bar, sched=None) -> list[float]:
    """Train for ``epochs``: ``step(batch)`` returns the batch's loss (run under ``placement``'s
    autocast); return the mean loss per epoch.  ``bar`` (a task of :mod:`occgen.core.progress`)
    advances a step at a time and notes the running loss."""
    losses = []
    for epoch in range(epochs):
        model.train()
        total, count = 0.0, 0
        for b in batches():
            with placement.autocast():
                loss = step(b).float()
            n = len(b[0]) if isinstance(b, (tuple, list)) else len(b)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if sched is not None:
                sched.step()
            total += float(loss.detach()) * n
            count += n
            bar.advance(1)
            bar.note(epoch=epoch + 1, loss=f"{total / count:.4f}")
        losses.append(total / count)
    bar.close()
    model.eval()
    return losses


def write_metrics(out_path: str, kind: str, metrics: dict) -> Path:
    """The metrics beside the checkpoint, as JSON."""
    path = Path(out_path).with_suffix(".metrics.json")  # apdc.pt -> apdc.metrics.json
    storage.write_whole(path, (json.dumps(metrics, indent=2) + "\n").encode())
    return path
