"""bench speed's source: pre-rendered frames, or the simulator live at the render the user asked for."""

from pathlib import Path

from bronchovo.cli import main as cli_main
from evaluation.bench_speed import source_command


def test_the_live_simulator_source_gets_the_ray_stride_and_the_replay_gets_the_frame_count():
    source, args = source_command(20.0, 5.0, "256x256", 7, None, ray_stride=2)
    assert source == "sim:7"
    assert args[args.index("--sim-ray-stride") + 1] == "2"
    assert args[args.index("--sim-size") + 1] == "256x256"
    source, args = source_command(20.0, 5.0, "256x256", 7, Path("/data/run"))
    assert source == "images:/data/run/frames"
    assert args[args.index("--max-frames") + 1] == "100"
    assert "--sim-ray-stride" not in args


def test_a_ray_stride_without_the_live_simulator_is_refused_in_one_line(capsys):
    assert cli_main(["bench", "speed", "--sim-ray-stride", "2"]) == 2
    err = capsys.readouterr().err
    assert "--sim-ray-stride needs --live-sim" in err
