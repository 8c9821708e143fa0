"""Where the shipped model weights are: ``$BRONCHOVO_MODELS``, else the repository's ``models/``."""

from __future__ import annotations

import os
from pathlib import Path

REPO_MODELS = Path(__file__).resolve().parents[1] / "models"


def models_dir() -> Path:
    return Path(os.environ.get("BRONCHOVO_MODELS") or REPO_MODELS)


# The shipped weights each perception service loads unless given --weights (models/README.md).
DEFAULT_WEIGHT_FILES = {"detector": "lumen_yolov8n_int8.onnx", "depth": "depth_unet.onnx"}


def default_weights(service: str) -> Path:
    return models_dir() / DEFAULT_WEIGHT_FILES[service]
