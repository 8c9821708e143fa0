"""The whole pipeline over mutual TLS with the access policy, from the shipped scripts and template."""

import os
import shutil
import subprocess

import pytest

from shared.recording import iter_recorded
from tests.helpers import REPO, run_cli

pytestmark = [
    pytest.mark.e2e,
    pytest.mark.skipif(shutil.which("openssl") is None, reason="the certificate scripts need openssl"),
]

SERVICES = ("source", "detector", "depth", "vo", "observer", "recorder")


def test_bronchovo_up_runs_every_service_over_mtls_with_its_own_identity(tmp_path):
    secrets = tmp_path / "zenoh"
    for script, env in (("make_certs.sh", {}), ("make_configs.sh", {"SECRETS_PATH": str(secrets)})):
        subprocess.run(
            ["bash", str(REPO / "deploy" / "zenoh" / script), str(secrets), *SERVICES],
            check=True,
            capture_output=True,
            env={**os.environ, **env},
            timeout=120,
        )
    recording = tmp_path / "secured.mcap"
    result = run_cli(
        "up", "--source", "sim:3", "--sim-duration", "4", "--protocol", "tls",
        "--zenoh-config-dir", str(secrets), "--record", str(recording), "--log-dir", str(tmp_path / "logs"),
        timeout=240,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    counts: dict[str, int] = {}
    for _key, stream, *_ in iter_recorded(recording):
        if stream is not None:
            counts[stream.value] = counts.get(stream.value, 0) + 1
    # Each stream came from the one identity the policy allows to publish it, over TLS.
    for stream in ("frame", "lumens", "depth", "heading", "vo", "looming", "state", "truth"):
        assert counts.get(stream, 0) >= 20, counts
