import pytest

from shared.errors import ConfigError
from shared.launcher import plan


def test_every_child_listens_on_its_own_port_and_each_pair_has_one_link():
    commands = plan(
        "images:x", ("source", "depth", "recorder"), "r.mcap", ports=[7001, 7002, 7003], python="py"
    )
    source, depth, recorder = commands
    assert source.argv[:3] == ("py", "-m", "services.source")
    assert source.listen == "tcp/127.0.0.1:7001" and "--connect" not in source.argv
    assert depth.argv.count("--connect") == 1 and "tcp/127.0.0.1:7001" in depth.argv
    assert recorder.argv.count("--connect") == 2
    assert {"tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"} <= set(recorder.argv)
    assert "--wait-for" in source.argv and "depth,recorder" in source.argv


def test_default_services_are_the_whole_pipeline_and_the_recorder_only_with_a_file():
    pipeline = ["source", "detector", "depth", "vo", "observer"]
    assert [c.name for c in plan("images:x", None, None, ports=[1, 2, 3, 4, 5])] == pipeline
    assert [c.name for c in plan("images:x", None, "r.mcap", ports=[1, 2, 3, 4, 5, 6])] == pipeline + [
        "recorder"
    ]


def test_service_args_reach_only_their_service():
    commands = plan(
        "images:x", ("source", "observer"), None, ports=[1, 2], service_args={"observer": ("--x", "1")}
    )
    source, observer = commands
    assert observer.argv[-2:] == ("--x", "1") and "--x" not in source.argv


@pytest.mark.parametrize(
    "only,record,match",
    [
        (("source", "bogus"), None, "unknown services"),
        (("recorder",), None, "--record"),
    ],
)
def test_bad_selections_are_config_errors(only, record, match):
    with pytest.raises(ConfigError, match=match):
        plan("images:x", only, record)


def test_the_secured_plan_links_over_tls_and_gives_each_service_its_own_identity(tmp_path):
    for name in ("source", "observer"):
        (tmp_path / f"{name}.json5").write_text("{}")
    source, observer = plan(
        "images:x", ("source", "observer"), None, ports=[1, 2], protocol="tls", zenoh_config_dir=str(tmp_path)
    )
    assert source.listen == "tls/127.0.0.1:1" and "tls/127.0.0.1:1" in observer.argv
    assert source.argv[source.argv.index("--config") + 1] == str(tmp_path / "source.json5")
    assert observer.argv[observer.argv.index("--config") + 1] == str(tmp_path / "observer.json5")
    with pytest.raises(ConfigError, match="no Zenoh config for detector"):
        plan("images:x", ("detector",), None, ports=[1], protocol="tls", zenoh_config_dir=str(tmp_path))
