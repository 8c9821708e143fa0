"""Two hosts in network namespaces: perception and cart, joined by a veth pair, then the link abused."""

import pytest

from evaluation.two_host import namespaces_permitted, run

pytestmark = pytest.mark.e2e

WHY_NOT = namespaces_permitted()


# fused_fps is how fast the fused seq advances: the source's rate while the pipeline keeps up, and
# near 0 when it stalls. The source asks for 10 fps, but the live simulator renders at 3.5-4 fps on
# this machine when other work shares its two cores (seen in suite runs), so 5 fps tested the
# machine's load, not the link. A stalled or broken link is well below this floor;
# `bronchovo bench two-host` prints the real figure.
MIN_FUSED_FPS = 2.0


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    if WHY_NOT:
        pytest.skip(f"no network namespaces here: {WHY_NOT}")
    return run(
        seed=0, clean_s=6.0, impaired_s=10.0, down_s=3.0, after_s=5.0, work_dir=tmp_path_factory.mktemp("two")
    )


def test_the_pipeline_works_across_the_link(report):
    clean = report["phases"]["clean"]
    assert clean["ok_fraction"] > 0.9, clean
    assert clean["fused_fps"] > MIN_FUSED_FPS, clean
    recorded = report["cart_recording"]
    # The cart recorded what perception published, across the link.
    for stream in ("frame", "lumens", "depth", "heading", "vo", "looming", "state"):
        assert recorded[stream]["messages"] > 50, (stream, recorded)


def test_it_keeps_working_under_delay_and_loss(report):
    impaired = report["phases"]["impaired"]
    assert impaired["fused_fps"] > MIN_FUSED_FPS, impaired
    assert impaired["ok_fraction"] > 0.9, impaired
    # Every service's counters are in /health; the impairment cost no message (TCP resent the packets).
    assert report["drops_impaired"]["observer"], report["drops_impaired"]


def test_the_packets_lost_on_the_link_are_counted(report):
    if not report["loss_percent"]:
        pytest.skip(f"no packet loss can be made here: {report['impairment']}")
    packets = report["phases"]["impaired"]["packets"]
    assert sum(end["dropped"] for end in packets.values()) > 0, packets


def test_it_recovers_on_its_own_after_the_link_was_down(report):
    down = report["link_down"]
    assert down["recovered_after_up_s"] is not None, down
    assert set(down["statuses"]) & {"degraded", "lost"}, "the cart must notice the link is down"
    assert report["restarts"] == 0, "recovery must come from the transport, not from restarts"
    assert report["phases"]["after_link_down"]["fused_fps"] > MIN_FUSED_FPS
    assert report["exit_codes"] == {"perception": 0, "cart": 0, "relay": 0}
