"""Data-parallel training across processes with ``torch.distributed``, launched by ``torchrun``.

``torchrun --nproc-per-node N -m dglmapsparse train ...`` starts N ranks, each with the
environment torchrun sets (``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR`` ...); ``dglmapsparse train``
alone is one process, as before, and runs none of this. Every rank builds the same seeded epoch
order, takes its share of each step's map images (``share``), and its loss is its part of the
one-process step loss (``losses.total_loss`` with ``point_weight`` and ``n_images``), so that the
parts' gradients, all-reduced, are the gradient one process gets from the whole step. The backend
is ``gloo``: training runs on the CPU (``score`` alone takes ``--device``), so ``nccl``, which
needs CUDA tensors, has nothing to carry.

May import: nothing of the package.
"""

import os
import time
from contextlib import contextmanager
from datetime import timedelta

import numpy as np
import torch

# a rank waits at its next collective while rank 0 validates (33 s an epoch on `dense`): generous
TIMEOUT = timedelta(minutes=60)
_IN_FLIGHT = []  # the tensors of this process's collectives, until the process group is gone


def world():
    """(rank, world size) from torchrun's environment; (0, 1) for a plain process."""
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


@contextmanager
def process_group():
    """The gloo process group for the block where torchrun started several ranks; nothing otherwise."""
    import torch.distributed as dist

    rank, size = world()
    if size == 1 or dist.is_initialized():
        yield rank, size
        return
    dist.init_process_group("gloo", timeout=TIMEOUT)
    store = dist.distributed_c10d._get_default_store()
    yield rank, size
    # Only after a run every rank finished: a rank that failed exits as it is, and torchrun stops the
    # others (a teardown there would wait on them). Gloo's teardown joins its worker threads while
    # holding the GIL, and a worker thread that still frees a finished work's tensors needs the GIL:
    # a deadlock (seen here, 2 of about 12 two-rank runs). The collectives' tensors are kept alive
    # past the teardown (``_IN_FLIGHT``), so freeing a work frees none, and the sleep lets the
    # threads drop their last works first. Rank 0, whom the others' collectives need, goes last.
    time.sleep(0.5)
    if rank:
        dist.destroy_process_group()
        store.set(f"dglmapsparse-left-{rank}", "1")
    else:
        store.wait([f"dglmapsparse-left-{r}" for r in range(1, size)], TIMEOUT)
        dist.destroy_process_group()
    _IN_FLIGHT.clear()


def barrier():
    import torch.distributed as dist

    if dist.is_initialized():
        dist.barrier()


def share(images, rank, size):
    """Rank ``rank``'s part of a step's ``images``: contiguous, sizes differ by at most one."""
    return np.array_split(np.asarray(images), size)[rank]


def multiplicity(parts_points, n_points):
    """How many ranks' parts observe each point (``parts_points``: each part's point ids)."""
    count = np.zeros(n_points, np.int64)
    for points in parts_points:
        count[points] += 1
    return count


def all_reduce_sum(values):
    """Element-wise sum over the ranks of a list of floats (the step's logged loss parts)."""
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64)
    if dist.is_initialized():
        dist.all_reduce(t)
        _IN_FLIGHT.append(t)  # see process_group
    return t.tolist()


class StepModule(torch.nn.Module):
    """The model behind one ``forward``: DistributedDataParallel syncs the gradients of what goes
    through its own ``forward`` only, and a step calls ``forward``, ``forward_sums`` or
    ``forward_table`` (``method``). ``method`` None: a zero attached to every weight, for a rank
    with no image in a step, which must still take part in the gradients' all-reduce."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, method, *args):
        if method is None:
            return sum(p.sum() for p in self.model.parameters()) * 0.0
        return getattr(self.model, method)(*args)


def data_parallel(model):
    """``model`` behind DistributedDataParallel (weights broadcast from rank 0)."""
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(StepModule(model))
