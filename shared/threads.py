"""One compute thread per library in each process of the pipeline.

See docs/decisions.md, "One compute thread per library in each process".
"""

from __future__ import annotations

import os

THREAD_VARIABLES = (
    "OPENBLAS_NUM_THREADS",
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENCV_FOR_THREADS_NUM",
)


def one_thread_per_library() -> None:
    """Set each library's thread-pool variable (``THREAD_VARIABLES``) to 1.

    The pools are sized when the libraries load, so this has to run before numpy, torch or OpenCV is
    imported: the ``services`` and ``bronchovo`` packages call it on import. A variable the user has
    set is left alone (a GPU box with cores to spare may want wider pools).
    """
    for name in THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
