import os
import subprocess
import sys

import pytest

from shared.threads import THREAD_VARIABLES
from tests.helpers import REPO

PROBE = (
    "import {package}, os, cv2, numpy, torch; "
    "print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['OMP_NUM_THREADS'], cv2.getNumThreads(), "
    "torch.get_num_threads())"
)


def _probe(package: str, **env: str) -> list[str]:
    clean = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES} | env
    out = subprocess.run(
        [sys.executable, "-c", PROBE.format(package=package)],
        cwd=REPO,
        env=clean,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    return out.stdout.split()


@pytest.mark.parametrize("package", ["services", "bronchovo"])
def test_a_service_or_command_process_gives_each_library_one_thread(package):
    assert _probe(package) == ["1", "1", "1", "1"]


def test_a_thread_count_the_user_set_is_kept():
    openblas, omp, opencv, _torch = _probe("services", OMP_NUM_THREADS="2", OPENCV_FOR_THREADS_NUM="2")
    assert (openblas, omp, opencv) == ("1", "2", "2")
