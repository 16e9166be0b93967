"""Where the policy runs: a device name checked once, with one-line errors.

    device = resolve_device("auto")     # cuda when torch.cuda.is_available(), else cpu; also "cpu", "cuda", "cuda:N"
"""

from __future__ import annotations

import re

import torch

from e3flow.errors import UserError

DEVICE_PATTERN = re.compile(r"auto|cpu|cuda(:\d+)?")
PRECISIONS = ("fp32", "bf16")
#: the --device help of every command that runs a policy
DEVICE_HELP = "where the policy runs: auto (cuda when present), cpu, cuda, cuda:N (default: %(default)s)"


def check_device_name(name: str, what: str = "device") -> None:
    """A ValueError unless ``name`` is 'auto', 'cpu', 'cuda' or 'cuda:N' (whether it exists here is not asked)."""
    if not isinstance(name, str) or not DEVICE_PATTERN.fullmatch(name):
        raise ValueError(f"{what} must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {name!r}")


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """'auto' -> cuda when present, else cpu; a CUDA device this machine lacks is a UserError.
    Under torchrun a bare 'cuda' (or 'auto') is the process's own GPU, cuda:LOCAL_RANK."""
    check_device_name(name)
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise UserError(f"device {name!r}: this machine has no CUDA device (torch.cuda.is_available() is False); "
                        f"use --device cpu")
    device = torch.device(name if ":" in name else f"cuda:{local_rank}")
    if device.index >= torch.cuda.device_count():
        raise UserError(f"device {name!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


def autocast(device: torch.device, precision: str):
    """The forward pass's autocast context: bf16 on CUDA only (weights, gradients and optimizer state stay fp32)."""
    if precision == "bf16" and device.type != "cuda":
        raise UserError(f"precision 'bf16' runs on CUDA only, and the device is {device}: use --precision fp32")
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=precision == "bf16")
