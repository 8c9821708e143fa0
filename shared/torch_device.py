"""Which device a perception network runs on: ``--device auto|cpu|cuda|cuda:N`` (torch imported lazily).

``auto`` takes the GPU when torch sees one and the CPU otherwise, so the same command runs on the
GPU box and on a laptop; naming ``cuda`` where there is none is a configuration error, not a
silent fall-back to a CPU that cannot keep up.
"""

from __future__ import annotations

from shared.errors import ConfigError

DEVICE_CHOICES_HELP = "auto (the GPU if torch sees one), cpu, cuda or cuda:N"


def torch_device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise ConfigError(f"--device {name!r}: {exc}; use {DEVICE_CHOICES_HELP}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(
                f"--device {name}: torch {torch.__version__} sees no CUDA device "
                f"(built for CUDA {torch.version.cuda or 'none'}); use --device cpu or auto"
            )
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(f"--device {name}: there are {torch.cuda.device_count()} CUDA devices")
    elif device.type != "cpu":
        raise ConfigError(f"--device {name}: use {DEVICE_CHOICES_HELP}")
    return device
