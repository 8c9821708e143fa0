import pytest

from bronchovo.launcher import plan
from shared.errors import ConfigError


def test_every_child_listens_on_its_own_port_and_connects_to_all_others():
    commands = plan("images:x", ("source", "recorder"), "r.mcap", ports=[7001, 7002], python="py")
    source, recorder = commands
    assert source.argv[:3] == ("py", "-m", "services.source")
    assert source.listen == "tcp/127.0.0.1:7001" and "tcp/127.0.0.1:7002" in source.argv
    assert recorder.listen == "tcp/127.0.0.1:7002" and "tcp/127.0.0.1:7001" in recorder.argv
    assert "--wait-for" in source.argv and "recorder" in source.argv


def test_default_services_are_those_built_and_the_recorder_only_with_a_file():
    assert [c.name for c in plan("images:x", None, None, ports=[1, 2, 3])] == ["source", "detector", "depth"]
    assert [c.name for c in plan("images:x", None, "r.mcap", ports=[1, 2, 3, 4])] == [
        "source",
        "detector",
        "depth",
        "recorder",
    ]


@pytest.mark.parametrize(
    "only,record,match",
    [
        (("source", "bogus"), None, "unknown services"),
        (("source", "vo"), None, "not built yet"),
        (("recorder",), None, "--record"),
    ],
)
def test_bad_selections_are_config_errors(only, record, match):
    with pytest.raises(ConfigError, match=match):
        plan("images:x", only, record)
