"""Where a run computes and in which numerics: the ``device``, ``bf16`` and ``compile`` settings.

``device="auto"`` is CUDA when torch sees a GPU, else the CPU. ``bf16="auto"`` is bf16 autocast where
the hardware computes bf16 natively (CUDA GPUs that support it; CPUs with AVX-512-BF16 or AMX) and fp32
elsewhere (an AVX2-only CPU emulates bf16 at ~6x the fp32 step time). Both are resolved once, when a
run starts (:func:`training.config.resolve_numerics`): the run's config.json, its ledger row and its config hash hold
the resolved ``bf16`` (a bool), so a hash always names the numerics a model was trained in, and a row
trained with ``bf16="auto"`` shares its hash with one that asked for the same value explicitly.

The device itself is not part of the hash (it says where a run ran, like ``num_threads``); the row
records it (:func:`device_info`). Everything device-specific in training goes through this module;
the CUDA-only branches are: the CUDA RNG state in checkpoints, ``torch.cuda.synchronize`` for timing,
and the GPU name in the row (docs/training.md, "Devices and numerics").
"""

from __future__ import annotations

import contextlib
from typing import Any

import torch

from training.errors import ConfigError


def resolve_device(name: str) -> torch.device:
    """``"auto"`` → ``cuda`` when available, else ``cpu``; anything else as torch spells it
    (``cpu``, ``cuda``, ``cuda:1``, ``mps``). A device torch cannot use is refused here, with the reason."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError) as exc:
        raise ConfigError(f"config device={name!r}: not a torch device ({exc}); use auto, cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"config device={name!r}: this torch ({torch.__version__}) sees no CUDA GPU; use auto or cpu")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(f"config device={name!r}: only {torch.cuda.device_count()} CUDA device(s) here")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"config device={name!r}: MPS is not available here; use auto or cpu")
    return dev


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether ``device`` computes bf16 natively (without it bf16 autocast is emulated and slow)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if dev.type == "cpu":
        cpu = torch.cpu
        return bool(cpu._is_avx512_bf16_supported() or cpu._is_amx_tile_supported())
    return False


def resolve_bf16(setting: bool | str, device: torch.device | str) -> bool:
    """The ``bf16`` setting as a bool: ``"auto"`` → :func:`native_bf16` on ``device``."""
    return native_bf16(device) if setting == "auto" else bool(setting)


def autocast(device: torch.device, bf16: bool) -> contextlib.AbstractContextManager[Any]:
    """bf16 autocast on ``device`` when ``bf16``, else nothing (fp32)."""
    if not bf16:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def synchronize(device: torch.device) -> None:
    """Wait for queued GPU work (for honest timings); nothing on the CPU."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def rng_state(device: torch.device) -> dict[str, Any]:
    """Every torch RNG stream a step on ``device`` draws from (dropout on CUDA uses the CUDA one)."""
    state: dict[str, Any] = {"cpu": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: Any, device: torch.device) -> None:
    if isinstance(state, torch.Tensor):  # checkpoints from before devices: the CPU stream only
        torch.set_rng_state(state)
        return
    torch.set_rng_state(state["cpu"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def device_info(device: torch.device) -> dict[str, Any]:
    """What the ledger row says about the device a run trained on."""
    info: dict[str, Any] = {"device": str(device), "torch": torch.__version__}
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
        info["cuda"] = torch.version.cuda
    elif device.type == "cpu":
        info["cpu_capability"] = torch.backends.cpu.get_cpu_capability()
        info["native_bf16"] = native_bf16("cpu")
    return info
