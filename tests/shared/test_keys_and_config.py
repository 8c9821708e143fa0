import argparse

import pytest

from shared.errors import ConfigError
from shared.keys import KeySpace
from shared.messages import Stream
from shared.zenoh_config import add_zenoh_arguments, keyspace_from, zenoh_flags, zenoh_settings


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    return parser.parse_args(list(argv))


def test_keys_follow_prefix_scope_stream():
    keys = KeySpace("lab/bronchovo", "scope-1")
    assert keys.stream(Stream.FRAME) == "lab/bronchovo/scope-1/frame"
    assert keys.alive("detector") == "lab/bronchovo/scope-1/alive/detector"
    assert keys.everything() == "lab/bronchovo/scope-1/**"
    assert keys.stream_of("lab/bronchovo/scope-1/state") is Stream.STATE
    assert keys.stream_of("lab/bronchovo/other/state") is None
    assert keys.stream_of("lab/bronchovo/scope-1/alive/x") is None


@pytest.mark.parametrize("prefix,scope", [("a/*", "s"), ("a", "s/t"), ("", "s"), ("a//b", "s"), ("a", "$x")])
def test_wildcards_and_empty_chunks_are_refused(prefix, scope):
    with pytest.raises(ConfigError):
        KeySpace(prefix, scope)


def test_defaults_are_peer_without_multicast():
    settings = zenoh_settings(_args(), env={})
    assert settings["mode"] == "peer" and settings["multicast"] is False
    assert settings["connect"] == [] and settings["listen"] == []


def test_environment_is_read_and_flags_win():
    env = {
        "BRONCHOVO_ZENOH_MODE": "client",
        "BRONCHOVO_ZENOH_CONNECT": "tcp/10.0.0.1:7447, tcp/h:1",
        "BRONCHOVO_ZENOH_CFG": "a/b:1;c:true",
        "BRONCHOVO_SCOPE": "s2",
    }
    settings = zenoh_settings(_args(), env=env)
    assert settings["mode"] == "client"
    assert settings["connect"] == ["tcp/10.0.0.1:7447", "tcp/h:1"]
    assert settings["cfg"] == [("a/b", "1"), ("c", "true")]
    assert keyspace_from(_args(), env=env).scope == "s2"
    flagged = zenoh_settings(_args("--mode", "peer", "--connect", "tcp/127.0.0.1:1"), env=env)
    assert flagged["mode"] == "peer" and flagged["connect"] == ["tcp/127.0.0.1:1"]


def test_bad_cfg_and_missing_config_file_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="KEY:VALUE"):
        zenoh_settings(_args("--cfg", "novalue"), env={})
    with pytest.raises(ConfigError, match=str(tmp_path / "nope.json5")):
        zenoh_settings(_args("--config", str(tmp_path / "nope.json5")), env={})


def test_flags_reproduce_settings():
    args = _args("--listen", "tcp/127.0.0.1:5", "--connect", "tcp/127.0.0.1:6", "--cfg", "x:1", "--multicast")
    settings = zenoh_settings(args, env={})
    keys = KeySpace("p", "s")
    again = zenoh_settings(_args(*zenoh_flags(settings, keys)), env={})
    assert again == settings
    assert keyspace_from(_args(*zenoh_flags(settings, keys)), env={}) == keys


def test_build_config_applies_settings():
    from shared.zenoh_config import build_zenoh_config

    settings = zenoh_settings(_args("--listen", "tcp/127.0.0.1:7999"), env={})
    conf = build_zenoh_config(settings)
    assert "7999" in conf.get_json("listen/endpoints")
    assert conf.get_json("scouting/multicast/enabled") == "false"
    with pytest.raises(ConfigError):
        build_zenoh_config(settings | {"cfg": [("not/a/real/key", "1")]})


def test_transmit_batches_are_allocated_when_a_link_opens_unless_a_flag_says_otherwise():
    from shared.zenoh_config import TX_ALLOCATION_KEY, build_zenoh_config

    conf = build_zenoh_config(zenoh_settings(_args(), env={}))
    assert conf.get_json(TX_ALLOCATION_KEY) == '"init"'
    settings = zenoh_settings(_args("--cfg", f'{TX_ALLOCATION_KEY}:"lazy"'), env={})
    assert build_zenoh_config(settings).get_json(TX_ALLOCATION_KEY) == '"lazy"'


def test_a_dropping_publisher_waits_a_frame_period_not_a_millisecond_unless_told_otherwise(tmp_path):
    from shared.zenoh_config import DROP_WAIT_KEY, build_zenoh_config

    assert build_zenoh_config(zenoh_settings(_args(), env={})).get_json(DROP_WAIT_KEY) == "30000"
    settings = zenoh_settings(_args("--cfg", f"{DROP_WAIT_KEY}:5000"), env={})
    assert build_zenoh_config(settings).get_json(DROP_WAIT_KEY) == "5000"
    chosen = tmp_path / "zenoh.json5"
    drop = "{congestion_control: {drop: {wait_before_drop: 2000}}}"
    chosen.write_text(f"{{transport: {{link: {{tx: {{queue: {drop}}}}}}}}}")
    settings = zenoh_settings(_args("--config", str(chosen)), env={})
    assert build_zenoh_config(settings).get_json(DROP_WAIT_KEY) == "2000"
