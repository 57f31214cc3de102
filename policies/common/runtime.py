"""How many CPU threads a policy's torch ops may use at inference.

Measured on the 2-core reference machine (``comani bench policy``): the small GraphPoint runs a
10-action chunk in ~43 ms with one torch thread and ~230 ms with two, because the evaluation
already runs one worker process per core and intra-op threads then fight over the same cores.
So inference defaults to one thread per process; ``COMANI_TORCH_THREADS`` or an explicit
``threads=`` overrides it (useful on a many-core machine with a single worker).
"""

from __future__ import annotations

import os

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
            raise ValueError(f"{THREADS_ENV}={raw!r} is not an integer; set it to a thread "
                             "count such as 1 or unset it") from None
    if threads < 1:
        raise ValueError(f"torch threads must be >= 1, got {threads}")
    return threads


def set_inference_threads(threads: int | None = None) -> int:
    """Apply :func:`inference_threads` to torch and return the count used."""
    import torch

    count = inference_threads(threads)
    if torch.get_num_threads() != count:
        torch.set_num_threads(count)
    return count
