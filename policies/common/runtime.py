"""How many CPU threads a policy's torch ops may use at inference.

Measured on the 2-core reference machine (``comani bench policy``): the small GraphPoint runs a
10-action chunk in ~43 ms with one torch thread and ~230 ms with two, because the evaluation
already runs one worker process per core and intra-op threads then fight over the same cores.
So inference defaults to one thread per process; ``COMANI_TORCH_THREADS`` or an explicit
``threads=`` overrides it (useful on a many-core machine with a single worker).
"""

from __future__ import annotations

import os

from comani.errors import CoManiValueError

DEFAULT_INFERENCE_THREADS = 1
THREADS_ENV = "COMANI_TORCH_THREADS"


def inference_threads(threads: int | None = None) -> int:
    """The thread count to use: ``threads`` if given, else ``$COMANI_TORCH_THREADS``, else 1."""
    if threads is None:
        raw = os.environ.get(THREADS_ENV, "").strip()
        if not raw:
            return DEFAULT_INFERENCE_THREADS
        try:
            threads = int(raw)
        except ValueError:
            raise CoManiValueError(f"{THREADS_ENV}={raw!r} is not an integer; set it to a thread "
                                   "count such as 1 or unset it") from None
    if threads < 1:
        raise CoManiValueError(f"torch threads must be >= 1, got {threads}")
    return threads


def set_inference_threads(threads: int | None = None) -> int:
    """Apply :func:`inference_threads` to torch and return the count used."""
    import torch

    count = inference_threads(threads)
    if torch.get_num_threads() != count:
        torch.set_num_threads(count)
    return count


# -- devices and precision ------------------------------------------------------------------

DEVICE_ENV = "COMANI_DEVICE"
DEVICE_CHOICES = "auto, cpu, cuda or cuda:N"
PRECISIONS = ("float32", "bfloat16")


def resolve_device(spec: str | None = None) -> str:
    """``auto|cpu|cuda[:N]`` -> a torch device string that exists here.

    ``None`` reads ``$COMANI_DEVICE`` (how ``comani evaluate --device`` reaches its worker
    processes without entering the run's identity), else ``cpu``. ``auto`` is CUDA when torch
    sees a GPU. Asking for CUDA without one is a bad argument (``ValueError``, one line).
    """
    raw = (spec if spec is not None else os.environ.get(DEVICE_ENV, "cpu")).strip().lower()
    if raw == "cpu":
        return "cpu"
    import torch

    if raw == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    kind, _, index = raw.partition(":")
    if kind != "cuda" or (index and not index.isdigit()):
        raise CoManiValueError(f"--device {raw!r} is not a device; choose {DEVICE_CHOICES}")
    if not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise CoManiValueError(f"--device {raw} asked for, but torch {torch.__version__} ({build}) "
                               "sees no CUDA GPU here; use --device cpu (or auto)")
    if index and int(index) >= torch.cuda.device_count():
        raise CoManiValueError(f"--device {raw}: this machine has {torch.cuda.device_count()} CUDA "
                               f"GPU(s) (cuda:0 .. cuda:{torch.cuda.device_count() - 1})")
    return raw


def resolve_precision(precision: str, device: str) -> str:
    """``auto`` -> bfloat16 autocast on CUDA, float32 on the CPU (see docs/graphpoint.md for the
    CPU measurement behind that default); ``float32``/``bfloat16`` as given."""
    if precision == "auto":
        return "bfloat16" if device.startswith("cuda") else "float32"
    if precision not in PRECISIONS:
        raise CoManiValueError(f"--precision {precision!r}; choose auto, {' or '.join(PRECISIONS)}")
    return precision
