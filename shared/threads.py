"""One compute thread per library in each process of the pipeline.

The services are separate processes that share the machine's cores (two on the cart PC this is
measured on), so their parallelism is between processes. numpy's OpenBLAS, OpenMP (torch's pool),
MKL and OpenCV each start a pool as wide as the machine by default, and those pools then fight each
other and the other services: in the renderer a (65536, 3) @ (3, 3) product took 12.8 ms with
OpenBLAS's default pool while the other core was busy, and 0.3 ms with one thread.

The pools are sized when the libraries load, so this has to run before numpy, torch or OpenCV is
imported: the ``services`` and ``bronchovo`` packages call it on import. A variable the user has
set is left alone (a GPU box with cores to spare may want wider pools).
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
    for name in THREAD_VARIABLES:
        os.environ.setdefault(name, "1")
