"""The trainer's distributed runtime: the process's rank, device and process group under torchrun,
the collectives the loop needs (an agreed stop, a gather of CPU tensors), the resumable sampler
that gives each rank its share of the samples, and the ranks' weight checksums.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import sys

import torch
import torch.distributed as dist
from torch.utils.data import Dataset, DistributedSampler, Sampler

from stereonet_ros.training.train.steps import TrainingError


class ResumableDistributedSampler(Sampler):
    """Endless indices from torch's DistributedSampler, epoch after epoch, starting at any sample
    position, so a resumed run continues with exactly the samples it would have seen."""

    def __init__(self, dataset: Dataset, *, rank: int, world: int, seed: int, shuffle: bool, start: int) -> None:
        self.inner = DistributedSampler(dataset, num_replicas=world, rank=rank, shuffle=shuffle, seed=seed,
                                        drop_last=True)
        self.start = start

    def __iter__(self):
        per_epoch = len(self.inner)
        epoch, offset = divmod(self.start, per_epoch)
        while True:
            self.inner.set_epoch(epoch)
            indices = list(self.inner)
            yield from indices[offset:]
            epoch, offset = epoch + 1, 0

    def __len__(self) -> int:
        return sys.maxsize


@dataclasses.dataclass
class Runtime:
    """This process's rank of ``world``, its device, and whether a process group joins them."""

    rank: int
    world: int
    device: torch.device
    distributed: bool

    @property
    def is_main(self) -> bool:
        return self.rank == 0


# What torch's env:// rendezvous reads; torchrun sets all four (and LOCAL_RANK) in every process.
RENDEZVOUS_VARIABLES = ("MASTER_ADDR", "MASTER_PORT", "RANK", "WORLD_SIZE")


def setup_runtime() -> Runtime:
    """The process's rank and device, and a process group where a launcher asks for one.

    A group (DDP) when WORLD_SIZE > 1, or WORLD_SIZE = 1 with the whole rendezvous set (torchrun
    --nproc_per_node 1). WORLD_SIZE = 1 without one (what some launchers and job schedulers set
    alone) is one process training on its own: there is nobody to meet. WORLD_SIZE > 1 without a
    complete rendezvous is a TrainingError naming what is missing.

    On CUDA the group has two backends: NCCL for the gradients (CUDA tensors) and gloo for the
    small CPU tensors the trainer exchanges (the stop flag, crop generator states, checksums),
    which NCCL refuses."""
    text = os.environ.get("WORLD_SIZE")
    try:
        world = int(text) if text is not None else 1
    except ValueError:
        world = 0
    if world < 1:
        raise TrainingError(f"WORLD_SIZE={text!r}: expected a whole number of processes, 1 or more")
    missing = [name for name in RENDEZVOUS_VARIABLES if not os.environ.get(name)]
    if world > 1 and missing:
        raise TrainingError(f"WORLD_SIZE={world} needs a rendezvous, but {', '.join(missing)} "
                            f"{'is' if len(missing) == 1 else 'are'} not set (torchrun sets them: "
                            "torchrun --nproc_per_node N -m stereonet_ros.training.train ...)")
    distributed = not missing  # WORLD_SIZE unset counts as missing
    rank = int(os.environ.get("RANK", "0")) if distributed else 0
    local_rank = int(os.environ.get("LOCAL_RANK", "0")) if distributed else 0
    cuda = torch.cuda.is_available()
    device = torch.device(f"cuda:{local_rank}" if cuda else "cpu")
    if cuda:
        torch.cuda.set_device(device)
    if distributed:
        dist.init_process_group(backend="cpu:gloo,cuda:nccl" if cuda else "gloo")
    return Runtime(rank=rank, world=world, device=device, distributed=distributed)


def agreed_stop(wants_to_stop: bool, runtime: Runtime) -> bool:
    """True on every rank when any rank wants to stop (its time limit): reduced before any
    collective that depends on it, so no rank meets its peers in a different collective."""
    if not runtime.distributed:
        return wants_to_stop
    flag = torch.tensor([1 if wants_to_stop else 0], dtype=torch.int32)  # CPU: gloo carries it
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    return bool(flag.item())

def gather_from_ranks(tensor: torch.Tensor, runtime: Runtime) -> list[torch.Tensor]:
    """Every rank's ``tensor`` (a CPU tensor of the same shape on each; gloo carries it), rank
    order; [tensor] alone without a process group."""
    if not runtime.distributed:
        return [tensor]
    gathered = [torch.empty_like(tensor) for _ in range(runtime.world)]
    dist.all_gather(gathered, tensor)
    return gathered


def report_checksums(out: pathlib.Path, model: torch.nn.Module, runtime: Runtime) -> None:
    """rank_checksums.txt in ``out`` (rank 0): each rank's sum and sum of squares of its weights,
    one line a rank; identical lines mean identical weights (the DDP check)."""
    checksum = torch.tensor([sum(float(p.detach().double().sum()) for p in model.parameters()),
                             sum(float((p.detach().double() ** 2).sum()) for p in model.parameters())],
                            dtype=torch.float64)
    gathered = gather_from_ranks(checksum, runtime)
    if runtime.is_main:
        (out / "rank_checksums.txt").write_text("\n".join(f"{g[0].item():.17g} {g[1].item():.17g}" for g in gathered))
