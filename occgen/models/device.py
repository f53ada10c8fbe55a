"""Where the networks run (``--device``) and in what arithmetic (``--precision``).

``--device auto`` is the first CUDA GPU when PyTorch sees one, else the CPU; ``cpu``, ``cuda`` and
``cuda:N`` name one.  ``--precision auto`` is bfloat16 mixed precision where the device computes it
natively (a CPU with AVX-512 BF16 or AMX, a CUDA GPU that supports bfloat16), else float32;
``fp32`` and ``bf16`` choose one.  Under bf16 the weights stay float32 and PyTorch's autocast runs
the convolutions and matrix products in bfloat16 (``torch.autocast``).

The resolved device and precision are what runs record (an embed manifest's config, a
checkpoint's config), so a resumed run on another kind of machine is told its results would differ.

Training computes on ``--threads`` CPU threads (:func:`cpu_threads`), whatever the process did
before: float sums split over another number of threads add in another order, so the same seed
gives other weights in their last bits.  A checkpoint records the threads and the CPU's vector
instruction set (:func:`cpu_capability`); a training reproduces bit for bit where both are the same.
"""

from __future__ import annotations

import contextlib
import os
import re
from dataclasses import dataclass
from functools import lru_cache

from ..core.config import setting
from ..core.errors import ConfigError

DEVICE_PATTERN = r"auto|cpu|cuda(:\d+)?"
PRECISIONS = ("auto", "fp32", "bf16")


def device_setting(what: str):
    return setting("auto", f"Where {what} runs: auto (a CUDA GPU when there is one, else the CPU), cpu, cuda or "
                           "cuda:N.", kind="str", pattern=DEVICE_PATTERN, metavar="DEVICE")


def precision_setting(what: str):
    return setting("auto", f"Arithmetic of {what}: auto (bf16 where the device computes it natively, else "
                           "fp32), fp32, or bf16 (mixed precision: bfloat16 convolutions and products, "
                           "float32 weights).", kind="str", choices=PRECISIONS)


def threads_setting(what: str):
    return setting(0, f"CPU threads {what} computes with (0: every core this process may use). The same seed "
                      "gives the same weights bit for bit on the same kind of CPU with the same threads; the "
                      "count used is recorded.", kind="int", min=0, max=4096, metavar="N")


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def cpu_threads(threads: int = 0):
    """Run the block on ``threads`` PyTorch CPU threads (0: :func:`usable_cores`), then give the
    process its own count back; yields the count used."""
    import torch

    before = torch.get_num_threads()
    used = threads or usable_cores()
    torch.set_num_threads(used)
    try:
        yield used
    finally:
        torch.set_num_threads(before)


def cpu_capability() -> str:
    """The vector instruction set PyTorch's CPU kernels use here (``AVX2``, ``AVX512``, ...)."""
    import torch

    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except AttributeError:
        return "unknown"


def cpu_description() -> str:
    """This machine's CPU as figures name it: its model and its widest vector kind, read from
    ``/proc/cpuinfo`` (``Intel(R) Xeon(R) Processor (AVX-512 and AMX)``, ``AMD EPYC (AVX2 only)``)."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:  # not Linux
        return "unknown CPU"
    name = next((line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")), "?")
    kind = "AVX-512 and AMX" if "amx_bf16" in text else ("AVX-512" if "avx512f" in text else "AVX2 only")
    return f"{name} ({kind})"


@lru_cache(maxsize=1)
def cpu_has_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AVX-512 BF16 or AMX), as oneDNN reports it."""
    import torch

    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


@dataclass(frozen=True)
class Placement:
    """A resolved device and precision."""

    device: str      # "cpu" or "cuda:N"
    precision: str   # "fp32" or "bf16"

    @property
    def kind(self) -> str:
        return self.device.split(":")[0]

    def torch_device(self):
        import torch

        return torch.device(self.device)

    def autocast(self):
        """The context the forward passes run in."""
        import torch

        if self.precision == "fp32":
            return contextlib.nullcontext()
        return torch.autocast(self.kind, dtype=torch.bfloat16)


def resolve(device: str = "auto", precision: str = "auto") -> Placement:
    """The device and precision ``device``/``precision`` name on this machine; a
    :class:`ConfigError` when the device is not there or cannot compute that precision."""
    import torch

    if not re.fullmatch(DEVICE_PATTERN, device or ""):
        raise ConfigError("device", device, "must be auto, cpu, cuda or cuda:N")
    if precision not in PRECISIONS:
        raise ConfigError("precision", precision, f"must be one of {', '.join(PRECISIONS)}")
    if device == "auto":
        device = "cuda:0" if torch.cuda.is_available() else "cpu"
    elif device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError("device", device, "names a CUDA GPU, but PyTorch sees none on this machine "
                                               "(use --device cpu or auto)")
        index = int(device.split(":")[1]) if ":" in device else 0
        if index >= torch.cuda.device_count():
            raise ConfigError("device", device, f"names GPU {index}, but this machine has "
                                               f"{torch.cuda.device_count()}")
        device = f"cuda:{index}"
    native = cpu_has_bf16() if device == "cpu" else torch.cuda.is_bf16_supported()
    if precision == "auto":
        precision = "bf16" if native else "fp32"
    return Placement(device, precision)
