"""Child processes as the launcher, benchmarks and tests start them: free loopback ports, a clean stop."""

from __future__ import annotations

import logging
import signal
import socket
import subprocess

log = logging.getLogger(__name__)

STOP_TIMEOUT_S = 5.0


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def stop_process(process: subprocess.Popen, name: str, timeout: float = STOP_TIMEOUT_S) -> int:
    """SIGINT (a service's clean stop), then SIGKILL after ``timeout``; the exit code."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop in %.0f s; killing it", name, timeout)
            process.kill()
            process.wait()
    return process.returncode
