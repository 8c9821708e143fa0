"""An onnxruntime session for a perception network: its threads, its device, and one clear error.

See docs/decisions.md, "The perception networks run as ONNX exports".
"""

from __future__ import annotations

from pathlib import Path

from shared.errors import ConfigError


def onnx_session(path: str | Path, threads: int, device: str, what: str):
    """(session, the device it runs on: "cpu" or "cuda") for the ONNX model at ``path``.

    ``device`` means what ``--device`` means for torch (:mod:`shared.torch_device`): ``auto`` takes
    CUDA where this onnxruntime has the provider, ``cpu`` never does, and ``cuda`` without it is a
    configuration error rather than a silent fall-back.
    """
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{what} weights not found: {path}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    gpu = "CUDAExecutionProvider" in ort.get_available_providers()
    if device.startswith("cuda") and not gpu:
        raise ConfigError(
            f"--device {device}: this onnxruntime has no CUDA provider; use the .pt weights "
            "(torch) on the GPU, or --device cpu"
        )
    providers = (
        ["CUDAExecutionProvider", "CPUExecutionProvider"]
        if gpu and device != "cpu"
        else ["CPUExecutionProvider"]
    )
    try:
        session = ort.InferenceSession(str(path), options, providers=providers)
    except Exception as exc:  # onnxruntime raises its own exception types for a bad file
        raise ConfigError(f"{path} is not a loadable ONNX model: {exc}") from None
    return session, ("cuda" if providers[0].startswith("CUDA") else "cpu")
