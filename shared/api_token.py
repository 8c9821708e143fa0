"""The REST API's bearer token, wherever it is read: by the observer that checks it and by our own
clients that send it (``bronchovo health``, the demo, the benchmarks and probes).

Precedence: a file named on the command line, then ``BRONCHOVO_API_TOKEN_FILE`` (a container
secret), then the token itself in ``BRONCHOVO_API_TOKEN``. A token that is too short, or has
characters a Bearer header cannot carry, is a configuration error.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path

from shared.errors import ConfigError

TOKEN_ENV = {"file": "BRONCHOVO_API_TOKEN_FILE", "value": "BRONCHOVO_API_TOKEN"}
MIN_TOKEN_CHARS = 16
# RFC 6750's b64token: what can follow "Bearer " in an Authorization header.
_TOKEN = re.compile(r"^[A-Za-z0-9\-._~+/]+=*$")


def api_token(path: str | None = None, env: Mapping[str, str] | None = None) -> str | None:
    """The token from ``path``, then the environment; None if none is set."""
    env = os.environ if env is None else env
    path = path or env.get(TOKEN_ENV["file"]) or None
    if path:
        try:
            token = Path(path).read_text().strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"API token file {path}: {getattr(exc, 'strerror', None) or exc}") from None
        where = f"file {path}"
    else:
        token = env.get(TOKEN_ENV["value"], "").strip()
        if not token:
            return None
        where = TOKEN_ENV["value"]
    if len(token) < MIN_TOKEN_CHARS or not _TOKEN.match(token):
        raise ConfigError(
            f"API token from {where}: use at least {MIN_TOKEN_CHARS} characters of A-Z a-z 0-9 -._~+/ "
            "(e.g. openssl rand -hex 32)"
        )
    return token


def auth_headers(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """The Authorization header for a client of the REST API, if the environment names a token."""
    token = api_token(env=env)
    return {"Authorization": f"Bearer {token}"} if token else {}
