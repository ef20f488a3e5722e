"""Where torch work runs: ``--device auto`` (the default) is CUDA when torch sees a GPU, else the
CPU; ``--workers`` is how many threads torch and the RANSAC pool use (0: one per core).

May import: io_utils.
"""

import os
from contextlib import contextmanager

from .io_utils import InputError

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name="auto"):
    import torch

    if name not in DEVICES and not str(name).startswith("cuda:"):
        raise InputError(f"--device {name}", f"choose from {DEVICES} (or cuda:N)")
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if str(name).startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"--device {name}", "torch sees no CUDA device here")
    return str(name)


def worker_count(workers=0):
    if workers < 0:
        raise InputError(f"--workers {workers}", "needs 0 (one per core) or more")
    return workers or os.cpu_count() or 1


@contextmanager
def torch_threads(workers=0):
    """torch's intra-op threads set to ``workers`` (0: leave torch's own choice, one per core) for the block."""
    import torch

    before = torch.get_num_threads()
    if workers:
        torch.set_num_threads(workers)
    try:
        yield
    finally:
        torch.set_num_threads(before)
