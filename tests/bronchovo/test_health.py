"""``bronchovo health``: liveliness over a real Zenoh session, REST with and without the bearer token."""

import http.server
import threading

import pytest

from bronchovo.cli import build_parser
from bronchovo.health import check
from evaluation.loopback import open_session
from shared.bus import ZenohBus
from shared.keys import KeySpace
from shared.processes import free_ports

TOKEN = "s3cret-token-of-the-deployment"


class _Api(http.server.BaseHTTPRequestHandler):
    def do_GET(self):  # noqa: N802 - the stdlib's name
        ok = self.headers.get("Authorization") == f"Bearer {TOKEN}"
        self.send_response(200 if ok else 401)
        self.end_headers()

    def log_message(self, *args):
        pass


@pytest.fixture
def api():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Api)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/health"
    server.shutdown()
    server.server_close()


def _args(*argv):
    return build_parser().parse_args(["health", *argv])


def test_rest_needs_the_token_from_the_environment(api, monkeypatch, tmp_path, capsys):
    monkeypatch.delenv("BRONCHOVO_API_TOKEN", raising=False)
    monkeypatch.delenv("BRONCHOVO_API_TOKEN_FILE", raising=False)
    assert check(_args("--rest", api, "--timeout", "0.5")) == 1
    assert "HTTP 401" in capsys.readouterr().out
    secret = tmp_path / "api_token"
    secret.write_text(TOKEN + "\n")
    monkeypatch.setenv("BRONCHOVO_API_TOKEN_FILE", str(secret))
    assert check(_args("--rest", api)) == 0


@pytest.mark.integration
def test_liveliness_says_which_services_are_up(capsys):
    endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    keys = KeySpace(scope="healthcheck")
    with open_session(listen=[endpoint]) as session:
        bus = ZenohBus(session, keys, "detector")
        bus.announce()
        flags = ("--connect", endpoint, "--scope", keys.scope, "--timeout", "1.5")
        assert check(_args("detector", *flags)) == 0
        assert check(_args("detector", "vo", *flags)) == 1
        assert "not alive: vo" in capsys.readouterr().out
        bus.close()
