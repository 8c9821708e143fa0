"""bronchovo: vision-only bronchoscope navigation."""

from shared.threads import one_thread_per_library

one_thread_per_library()  # before the commands load numpy, torch or OpenCV (and for the services they start)
