"""The pipeline services, each runnable as `python -m services.<name>`."""

from shared.threads import one_thread_per_library

one_thread_per_library()  # before any service loads numpy, torch or OpenCV
