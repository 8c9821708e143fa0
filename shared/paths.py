"""Where the shipped model weights are: ``$BRONCHOVO_MODELS``, else the repository's ``models/``."""

from __future__ import annotations

import os
from pathlib import Path

REPO_MODELS = Path(__file__).resolve().parents[1] / "models"


def models_dir() -> Path:
    return Path(os.environ.get("BRONCHOVO_MODELS") or REPO_MODELS)
