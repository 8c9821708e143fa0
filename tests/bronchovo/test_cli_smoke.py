"""Every ``bronchovo`` verb, run as a user runs it with its smallest honest arguments, exits 0 and
prints its figures. A smoke test, not a timing: no figure is held to a bound here.

Each verb and sub-verb of ``bronchovo/commands/`` and the test that runs it (a bare name is a test
of this module). ``test_every_verb_is_named_in_this_table`` fails on a verb missing from it.

| verb | smoke test |
| --- | --- |
| `demo` | tests/e2e/test_backbone.py::test_the_demo_runs_with_no_setup |
| `up` | tests/e2e/test_backbone.py::test_image_folder_is_recorded_exactly_in_order |
| `up --dry-run` | tests/e2e/test_backbone.py::test_dry_run_prints_the_commands |
| `record info` | tests/e2e/test_backbone.py::test_record_info_reads_the_recording |
| `health` | tests/bronchovo/test_health.py::test_liveliness_says_which_services_are_up |
| `calibrate` | test_calibrate_prints_its_figures_and_writes_intrinsics_the_source_loads |
| `eval` | tests/evaluation/test_trajectory_eval.py::test_eval_scores_tum_files_writes_json_and_plots |
| `replay` | tests/e2e/test_replay.py::test_a_live_run_and_its_replay_agree_and_replays_repeat |
| `sim sequence` | tests/sim/test_outputs.py::test_sim_sequence_writes_every_output |
| `sim dataset` | tests/sim/test_outputs.py::test_sim_dataset_is_ultralytics_ready_with_depth_pairs |
| `sim preview` | tests/sim/test_outputs.py::test_sim_preview_writes_a_contact_sheet |
| `sim bench` | test_sim_bench_prints_render_fps_for_each_size |
| `sim tree` | test_sim_tree_prints_the_statistics_of_a_generated_tree |
| `train detector` | test_train_detector_runs_both_stages_and_ships_weights_with_a_card |
| `train depth` | test_train_depth_writes_weights_and_prints_validation_metrics |
| `export detector` | test_export_detector_writes_float_and_int8_models_beside_nothing_shipped |
| `export depth` | test_export_depth_writes_an_onnx_with_the_checkpoints_depth |
| `bench bus` | test_bench_bus_prints_latency_and_throughput_for_each_size |
| `bench recorder` | test_bench_recorder_counts_what_it_sent_and_what_was_recorded |
| `bench perception` | test_bench_perception_prints_latency_and_memory_of_each_stage |
| `bench depth` | test_bench_depth_prints_the_error_of_network_and_photometric_depth |
| `bench heading` | test_bench_heading_prints_each_pipelines_angle_to_the_airway |
| `bench vo` | test_bench_vo_prints_each_backends_fps_and_ate_and_the_cues_correlation |
| `bench accuracy` | test_bench_accuracy_writes_the_table_the_json_and_the_plots |
| `bench ablation` | test_bench_ablation_prints_the_fused_ate_with_each_oracle |
| `bench speed` | test_bench_speed_prints_fps_latency_per_stage_and_processes |
| `bench startup` | test_bench_startup_prints_each_services_liveliness_and_the_first_pose |
| `bench live` | test_bench_live_prints_the_pages_cost_frames_latency_and_the_slow_client |
| `bench faults` | tests/e2e/test_faults.py::test_each_killed_service_is_restarted_and_the_pipeline_resumes |
| `bench two-host` | tests/e2e/test_two_host.py::test_the_pipeline_works_across_the_link |
| `bench observer` | test_bench_observer_prints_each_presets_rmse_and_the_update_cost |
| `bench navigation` | tests/evaluation/test_bench_navigation.py::test_every_row_is_scored_in_the_map_frame |
| `bench clinical` | test_bench_clinical_prints_plain_and_clinical_figures_and_their_difference |

`bench faults` and `bench two-host` are run there through the functions the verbs call
(``run_drill``, ``run``), with shorter phases; their printers are not. `bench two-host` is skipped
where network namespaces are not permitted. `train detector` is given a dataset (``--data``): the
frames it renders without one take minutes.

Fly-throughs use seed 0 where a benchmark takes a seed, so that they share one cached mesh
(``~/.cache/bronchovo``); a cold cache costs about 10 s per tree once.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from bronchovo.cli import build_parser
from evaluation.browser import playwright_missing
from shared.calibration import Board
from shared.camera import Intrinsics
from tests.calibration_helpers import render_board_views, write_views
from tests.helpers import REPO, run_cli

TIMEOUT_S = 240
NUMBER = r"-?\d+(?:\.\d+)?"


def bronchovo(*args: str) -> str:
    """Run ``bronchovo ARGS``; its stdout, once it has exited 0."""
    result = run_cli(*args, timeout=TIMEOUT_S)
    assert result.returncode == 0, f"bronchovo {' '.join(args)} exited {result.returncode}:\n{result.stderr}"
    return result.stdout


def finite(*values) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


# --- the table ------------------------------------------------------------------------------------


def _table() -> dict[str, str]:
    rows = re.findall(r"^\| `([^`]+)` \| (\S+) \|$", __doc__, re.MULTILINE)
    return dict(rows)


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(actions[0].choices) if actions else {}


def _cli_verbs() -> set[str]:
    """``demo``, ``up``, ..., and for a verb with sub-verbs each of them: ``bench bus``, ..."""
    verbs = set()
    for name, parser in _subcommands(build_parser()).items():
        subs = _subcommands(parser)
        verbs |= {f"{name} {sub}" for sub in subs} if subs else {name}
    return verbs


def test_every_verb_is_named_in_this_table():
    table = _table()
    named = {verb.split(" --")[0] for verb in table}  # `up --dry-run` is a flag of `up`
    cli = _cli_verbs()
    assert not cli - named, f"verbs with no smoke test in this module's table: {sorted(cli - named)}"
    assert not named - cli, f"the table names verbs the CLI does not have: {sorted(named - cli)}"


def test_every_test_the_table_names_exists():
    for verb, test in _table().items():
        path, _, name = test.rpartition("::")
        source = (REPO / path).read_text() if path else Path(__file__).read_text()
        assert f"\ndef {name}(" in source, f"{verb}: {test} not found"


# --- sim ------------------------------------------------------------------------------------------


def test_sim_bench_prints_render_fps_for_each_size(tmp_path):
    out = bronchovo(
        "sim", "bench", "--sizes", "64x64,48x32", "--frames", "2", "--json", str(tmp_path / "s.json")
    )
    for size in ("64x64", "48x32"):
        for stride in (1, 2):
            assert re.search(
                rf"{size} ray stride {stride}: render {NUMBER} fps \({NUMBER} ms\), "
                rf"with lumen labels {NUMBER} fps",
                out,
            )
    assert re.search(rf"48x32 ray stride 2: .* PSNR {NUMBER} dB against stride 1", out)
    assert re.search(r"target \(>= 40 fps at 256x256 on one core\)", out) is None  # no 256x256 row here
    rows = json.loads((tmp_path / "s.json").read_text())
    assert [(r["width"], r["height"], r["ray_stride"]) for r in rows] == [
        (64, 64, 1),
        (64, 64, 2),
        (48, 32, 1),
        (48, 32, 2),
    ]
    assert all(finite(r["render_fps"], r["with_labels_fps"]) and r["triangles"] > 0 for r in rows)
    assert all(
        finite(r["psnr_db_vs_exact"]) and r["psnr_db_vs_exact"] > 20 for r in rows if r["ray_stride"] == 2
    )


def test_sim_tree_prints_the_statistics_of_a_generated_tree():
    stats = json.loads(bronchovo("sim", "tree", "--seed", "0"))
    assert stats["branches"] > stats["leaves"] > 0 and stats["generations"] >= 1
    angles = stats["branch_angle_deg"]
    assert finite(angles["min"], angles["mean"], angles["max"]) and angles["min"] <= angles["max"]


# --- calibrate ------------------------------------------------------------------------------------


def test_calibrate_prints_its_figures_and_writes_intrinsics_the_source_loads(tmp_path):
    truth = Intrinsics(320, 240, 280.0, 282.0, 161.3, 118.7, (-0.25, 0.08, 0.0, 0.0, 0.0))
    board = tmp_path / "board"
    write_views(board, render_board_views(truth, Board(9, 6, 3.0), 6, seed=1))
    out = bronchovo(
        "calibrate", str(board), "--board", "9x6", "--square-mm", "3", "--out", str(tmp_path / "k.json")
    )
    assert re.search(r"views: 6 images read, board found in 6, 6 fitted, \d+ used", out)
    assert re.search(rf"RMS reprojection error {NUMBER} px, mean per-view error {NUMBER} px", out)
    assert re.search(rf"fx {NUMBER} fy {NUMBER} cx {NUMBER} cy {NUMBER} px at 320x240", out)
    assert re.search(rf"dist( {NUMBER}){{5}}$", out, re.MULTILINE)
    intr = Intrinsics.load(tmp_path / "k.json")
    assert intr.model == "pinhole" and len(intr.dist) == 5 and finite(intr.fx, intr.fy, intr.cx, intr.cy)


# --- train ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    """Two 64x64 frames per split from the small trees tests/sim uses, by `bronchovo sim dataset`."""
    out = tmp_path_factory.mktemp("dataset")
    bronchovo(
        "sim", "dataset", "--out", str(out), "--train-seeds", "31", "--val-seeds", "32",
        "--duration", "1", "--every", "5", "--size", "64x64", "--generations", "4",
    )  # fmt: skip
    assert len(list((out / "images" / "train").glob("*.png"))) == 2
    return out


def test_train_detector_runs_both_stages_and_ships_weights_with_a_card(tiny_dataset, tmp_path):
    weights = tmp_path / "lumen.pt"
    out = bronchovo(
        "train", "detector", "--data", str(tiny_dataset / "dataset.yaml"), "--out", str(weights),
        "--runs", str(tmp_path / "runs"), "--unlabelled", str(tiny_dataset / "images" / "val"),
        "--epochs", "1", "--finetune-epochs", "1", "--imgsz", "64", "--batch", "2", "--threads", "1",
    )  # fmt: skip
    assert re.search(r"shipped: stage[12]", out)
    card = json.loads(weights.with_suffix(".json").read_text())
    assert weights.stat().st_size > 1_000_000  # a YOLOv8n checkpoint is about 6 MB
    assert card["pseudo_images"] == 2 and set(card["val_metrics"]) == {"stage1", "stage2"}
    for stage in card["val_metrics"].values():
        assert finite(*stage.values()) and all(0 <= v <= 1 for v in stage.values())


def test_train_depth_writes_weights_and_prints_validation_metrics(tiny_dataset, tmp_path):
    weights = tmp_path / "depth.pt"
    out = bronchovo(
        "train", "depth", "--data", str(tiny_dataset), "--out", str(weights),
        "--epochs", "1", "--batch", "2", "--threads", "1",
    )  # fmt: skip
    metrics = json.loads(out[out.index("{") :])
    for kind in ("metric", "median_scaled"):
        m = metrics[kind]
        assert finite(m["abs_rel"], m["rmse_mm"], m["delta_1_25"]) and 0 <= m["delta_1_25"] <= 1
    card = json.loads(weights.with_suffix(".json").read_text())
    assert card["train_images"] == card["val_images"] == 2 and card["epochs"] == 1


def test_train_depth_init_fine_tunes_the_given_weights(tiny_dataset, tmp_path):
    import torch

    shipped = REPO / "models" / "depth_unet.pt"
    weights = tmp_path / "depth.pt"
    bronchovo(
        "train", "depth", "--data", str(tiny_dataset), "--out", str(weights), "--init", str(shipped),
        "--epochs", "1", "--batch", "2", "--threads", "1", "--lr", "1e-7",
    )  # fmt: skip
    before = torch.load(shipped, weights_only=True)["state_dict"]
    after = torch.load(weights, weights_only=True)["state_dict"]
    # At a negligible learning rate the weights are the shipped ones: they were loaded, not drawn
    # (batch norm's running statistics still follow the new batches).
    learnt = [k for k in before if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert learnt and all(torch.allclose(before[k], after[k], atol=1e-4) for k in learnt)
    assert json.loads(weights.with_suffix(".json").read_text())["init"] == str(shipped)


# --- export ---------------------------------------------------------------------------------------


def _report(out: str) -> dict:
    """The JSON report an export prints last (ultralytics prints its own lines before it)."""
    return json.loads(re.search(r"^\{$.*", out, re.MULTILINE | re.DOTALL).group(0))


def test_export_detector_writes_float_and_int8_models_beside_nothing_shipped(tiny_dataset, tmp_path):
    from services.detector.model import LumenDetector

    shipped = REPO / "models" / "lumen_yolov8n.onnx"  # ultralytics exports beside the checkpoint
    before = shipped.read_bytes()
    out = bronchovo(
        "export", "detector", "--weights", str(REPO / "models" / "lumen_yolov8n.pt"),
        "--out", str(tmp_path / "d.onnx"), "--int8", str(tmp_path / "d8.onnx"),
        "--calibration-images", str(tiny_dataset / "images" / "train"),
    )  # fmt: skip
    agreement = _report(out)["int8_against_float"]
    assert agreement["frames"] == 2 and 0 <= agreement["found_again"] <= 1
    assert shipped.read_bytes() == before
    black = np.zeros((64, 64, 3), np.uint8)
    for model in ("d.onnx", "d8.onnx"):
        assert LumenDetector(tmp_path / model).detect(black).boxes_xyxy.shape[1] == 4
    nope = str(tmp_path / "nope.pt")
    missing = run_cli("export", "detector", "--weights", nope, "--out", str(tmp_path / "x"))
    assert missing.returncode != 0 and "nope.pt" in missing.stderr


def test_export_depth_writes_an_onnx_with_the_checkpoints_depth(tiny_dataset, tmp_path):
    out = bronchovo(
        "export", "depth", "--weights", str(REPO / "models" / "depth_unet.pt"),
        "--out", str(tmp_path / "depth.onnx"), "--calibration-images", str(tiny_dataset / "images" / "train"),
    )  # fmt: skip
    report = _report(out)
    assert report["frames"] == 2 and report["max_relative_difference"] < 1e-4
    assert (tmp_path / "depth.onnx").is_file()


def test_train_detector_init_must_exist(tmp_path):
    from services.detector.training import TrainParams, train_two_stage
    from shared.errors import ConfigError

    with pytest.raises(ConfigError, match="weights to fine-tune not found"):
        train_two_stage(
            tmp_path / "d.yaml", tmp_path, TrainParams(), None, 0.25, 1, 2, init=tmp_path / "x.pt"
        )


# --- bench ----------------------------------------------------------------------------------------

BUS_SIZES = (1000, 200_000, 1_000_000)


@pytest.mark.integration
def test_bench_bus_prints_latency_and_throughput_for_each_size(tmp_path):
    sizes = ",".join(map(str, BUS_SIZES))
    out = bronchovo(
        "bench", "bus", "--sizes", sizes, "--n", "5", "--burst", "5", "--json", str(tmp_path / "b.json")
    )
    rows = re.findall(rf"^ *(\d+) \| +{NUMBER}/{NUMBER} +\| +{NUMBER}/{NUMBER} +\|", out, re.MULTILINE)
    assert len(rows) == len(BUS_SIZES)
    assert re.search(rf"worst bus/raw ratio {NUMBER}", out)
    assert len(re.findall(r"\| raw \d+, bus \d+, full \d+$", out, re.MULTILINE)) == len(BUS_SIZES)
    results = json.loads((tmp_path / "b.json").read_text())["results"]
    for size, r in zip(BUS_SIZES, results, strict=True):
        assert r["payload_bytes"] == pytest.approx(size, rel=0.05)  # a raw frame of about that size
        for path in ("raw", "bus", "full"):
            assert finite(r[path]["p50_us"], r[path]["p95_us"]) and r[path]["p50_us"] > 0
            assert r[path]["n"] + r[path]["lost"] == 5
        assert finite(r["raw"]["throughput_MB_s"], r["full"]["throughput_MB_s"])


@pytest.mark.e2e
def test_bench_recorder_counts_what_it_sent_and_what_was_recorded(tmp_path):
    out = bronchovo(
        "bench", "recorder", "--seconds", "0.5", "--size", "64x48", "--json", str(tmp_path / "r.json")
    )
    for stream in ("frame", "truth", "looming"):
        assert re.search(rf"{stream} +published +\d+ +recorded +\d+ +lost \d+", out)
    assert re.search(r"kept up without loss: (yes|no)", out)
    figures = json.loads((tmp_path / "r.json").read_text())
    assert figures["sent"]["frame"] > 0 and finite(figures["achieved_fps"], figures["MB_per_s"])


def test_bench_perception_prints_latency_and_memory_of_each_stage(tmp_path):
    out = bronchovo(
        "bench", "perception", "--sizes", "64x64", "--frames", "2", "--json", str(tmp_path / "p.json")
    )
    stages = ("detector_torch", "detector_onnx", "detector_onnx_int8", "sort", "depth_torch", "depth_onnx")
    stages += ("depth_photometric", "heading")
    for stage in stages:
        assert re.search(rf"^{stage} +{NUMBER} / {NUMBER}", out, re.MULTILINE)
    assert re.search(r"peak RSS of this process: \d+ MB", out)
    (result,) = json.loads((tmp_path / "p.json").read_text())
    assert all(finite(result[s]["p50_ms"], result[s]["p95_ms"]) for s in stages)


def test_bench_depth_prints_the_error_of_network_and_photometric_depth(tmp_path):
    out = bronchovo(
        "bench", "depth", "--seeds", "0", "--duration", "0.5", "--every", "5",
        "--json", str(tmp_path / "d.json"),
    )  # fmt: skip
    result = json.loads((tmp_path / "d.json").read_text())
    scale = result.pop("scale_by_radius")
    for name, m in result.items():
        assert re.search(rf"^{name} +{NUMBER} +{NUMBER} +{NUMBER}$", out, re.MULTILINE)
        assert m["frames"] == 1 and finite(m["abs_rel"], m["rmse_mm"], m["delta_1_25"])
    # The one frame lands in one radius bin; the others say they have none.
    assert sum(b["frames"] for b in scale["bins"]) == 1 and scale["spread"] == 1.0
    (ratio,) = [b["median_ratio"] for b in scale["bins"] if b["frames"]]
    assert finite(ratio) and ratio > 0
    assert re.search(
        rf"network scale .* by the tip's airway radius:\n(  .* ({NUMBER}|-) \(\d+ frames\)\n){{4}}", out
    )


def test_bench_heading_prints_each_pipelines_angle_to_the_airway(tmp_path):
    out = bronchovo(
        "bench", "heading", "--seeds", "0", "--duration", "0.3", "--json", str(tmp_path / "h.json")
    )
    assert "3 frames" in out
    result = json.loads((tmp_path / "h.json").read_text())
    lead = result.pop("lead_lumen")
    assert set(result) == {
        "ours", "ours_lead_x3", "lead_by_truth_x3", "photometric_depth", "oracle", "optical_axis"
    }  # fmt: skip
    assert set(lead) == {"straight", "approach", "carina", "entered", "near_wall"}
    assert all(0 <= h["right"] <= h["frames"] <= 3 for h in lead.values())
    assert "lead lumen right (nearest the path's direction)" in out
    for name, s in result.items():
        if s["n"]:  # a pipeline without a valid heading on these frames prints no row
            row = rf"^{name} +{NUMBER} +{NUMBER} +{NUMBER} +{NUMBER} +{NUMBER} +{NUMBER}$"
            assert re.search(row, out, re.MULTILINE)
            assert finite(s["median"], s["p90"], s["mean"])
    assert result["optical_axis"]["n"] == 3
    assert re.search(
        r"^frames by situation: straight \d+, approach \d+, carina \d+, entered \d+, near_wall \d+$",
        out,
        re.M,
    )
    assert out.count("by situation, median / p90") == 2
    axis_rows = result["optical_axis"]["by_situation"]
    assert sum(axis_rows[sit]["axis"]["n"] for sit in axis_rows) == 3
    assert result["optical_axis"]["path"]["n"] == 3


def test_bench_vo_prints_each_backends_fps_and_ate_and_the_cues_correlation(tmp_path):
    out = bronchovo("bench", "vo", "--seeds", "0", "--duration", "0.5", "--json", str(tmp_path / "v.json"))
    summary = json.loads((tmp_path / "v.json").read_text())["summary"]
    assert set(summary) == {"orb", "sift", "flow"}
    for backend, s in summary.items():
        assert re.search(rf"{backend} mean ATE {NUMBER} mm, tracked \d+%, VO \d+ fps", out)
        assert finite(s["mean_ate_sim3_mm"], s["vo_fps"], s["looming_ms"])
    assert "looming cue against the true forward speed" in out


def test_bench_clinical_prints_plain_and_clinical_figures_and_their_difference(tmp_path):
    json_path = str(tmp_path / "c.json")
    out = bronchovo("bench", "clinical", "--seeds", "0", "--duration", "1", "--json", json_path)
    result = json.loads((tmp_path / "c.json").read_text())
    for name in ("plain", "clinical"):
        m = result["mean"][name]
        assert finite(m["recall"], m["precision"], m["vo_ate_mm"], m["fps"])
        assert re.search(rf"mean +{name}: recall {NUMBER} precision {NUMBER} VO ATE {NUMBER} mm", out)
    assert result["seeds"][0]["layout"]["found_fov_xywh"] is not None  # the source cropped
    assert re.search(rf"clinical - plain: recall \+?{NUMBER} points", out)


def test_bench_accuracy_writes_the_table_the_json_and_the_plots(tmp_path):
    # 11 frames at 10 fps: the fewest with one RPE pair over 10 frames.
    out = bronchovo("bench", "accuracy", "--seeds", "0", "--durations", "1.1", "--out", str(tmp_path))
    rows = ("orb", "sift", "flow", "ours (paper gains)", "ours (tuned gains)", "ours (drift gains)")
    for row in rows:
        assert re.search(rf"{re.escape(row)} {NUMBER} mm / {NUMBER} deg", out)
    assert "| **mean** |" in (tmp_path / "table.md").read_text()
    (sequence,) = json.loads((tmp_path / "accuracy.json").read_text())["per_sequence"]
    for row in rows:
        scores = sequence["scores"][row]
        assert finite(scores["ate_mm"]["rmse"], scores["rpe"]["rotation_deg_rmse"])
        assert scores["rpe"]["pairs"] == 1
    assert {p.name for p in tmp_path.glob("seq0_*.png")} == {"seq0_flow.png", "seq0_ours_drift.png"}


def test_sim_renders_the_phantom_look_and_refuses_two_appearances_or_an_unknown_one(tmp_path):
    common = ("--duration", "0.2", "--size", "64x64", "--generations", "3")
    out = tmp_path / "ph"
    bronchovo("sim", "sequence", "--out", str(out), "--look", "phantom", *common)
    assert json.loads((out / "meta.json").read_text())["config"]["look"] == "phantom"
    both = run_cli("sim", "sequence", "--out", str(out), "--look", "phantom", "--randomize", *common)
    assert both.returncode == 1 and "--look phantom and --randomize: choose one appearance" in both.stderr
    unknown = run_cli("sim", "sequence", "--out", str(out), "--look", "glass", *common)
    assert unknown.returncode != 0 and "look 'glass': one of default, phantom" in unknown.stderr
    assert "Traceback" not in both.stderr + unknown.stderr


def test_bench_accuracy_refuses_a_sequence_too_short_for_the_rpe(tmp_path):
    result = run_cli("bench", "accuracy", "--seeds", "0", "--durations", "1", "--out", str(tmp_path))
    assert result.returncode == 1
    assert "needs more than 10 frames" in result.stderr and "Traceback" not in result.stderr


def test_bench_ablation_prints_the_fused_ate_with_each_oracle(tmp_path):
    out = bronchovo(
        "bench", "ablation", "--seeds", "0", "--duration", "0.5", "--json", str(tmp_path / "a.json")
    )
    rows = json.loads((tmp_path / "a.json").read_text())["0"]
    assert set(rows) == {
        "flow VO",
        "ours",
        "ours + true heading",
        "ours + true speed",
        "ours + true heading and speed",
    }
    for name, scores in rows.items():
        assert re.search(rf"{re.escape(name)} {NUMBER} mm", out)
        assert finite(scores["ate_mm"]["rmse"])
    assert out.count("mean ATE (mm):") == 1


def test_bench_observer_prints_each_presets_rmse_and_the_update_cost(tmp_path):
    png = tmp_path / "study.png"
    out = bronchovo("bench", "observer", "--png", str(png), "--json", str(tmp_path / "o.json"))
    figures = json.loads((tmp_path / "o.json").read_text())
    for name, preset in figures["presets"].items():
        assert re.search(rf"{name}: mean RMSE {NUMBER} mm", out)
        assert finite(preset["mean_rmse_mm"], preset["max_rmse_mm"]) and preset["n"] == 10
    assert all(finite(us) and us > 0 for us in figures["update_cost_us"].values())
    assert re.search(rf"update cost .*paper {NUMBER} us/step", out)
    assert png.stat().st_size > 10_000 and (tmp_path / "study_tuned.png").stat().st_size > 10_000


@pytest.mark.e2e
def test_bench_speed_prints_fps_latency_per_stage_and_processes(tmp_path):
    out = bronchovo(
        "bench", "speed", "--rates", "5", "--duration", "1", "--size", "64x64",
        "--json", str(tmp_path / "s.json"),
    )  # fmt: skip
    assert re.search(rf"5 fps at 64x64: source {NUMBER} fps, fused {NUMBER} fps", out)
    assert re.search(r"stage latency from capture, p50 / p95 ms: lumens", out)
    assert re.search(r"highest rate that holds|no rate held", out)
    (r,) = json.loads((tmp_path / "s.json").read_text())
    assert r["exit_code"] == 0 and r["frames"] == 5 and r["states"] > 0
    assert finite(r["fused_fps"], r["latency_ms"]["state"]["p50"], r["latency_ms"]["state"]["p95"])
    assert set(r["processes"]) == {"source", "detector", "depth", "vo", "observer", "recorder"}


def test_bench_startup_prints_each_services_liveliness_and_the_first_pose(tmp_path):
    out = bronchovo(
        "bench", "startup", "--runs", "1", "--size", "64x64", "--timeout", "120",
        "--json", str(tmp_path / "s.json"),
    )  # fmt: skip
    assert re.search(rf"run 1: alive at \(s\) .*; first frame {NUMBER} s; first fused pose {NUMBER} s", out)
    (r,) = json.loads((tmp_path / "s.json").read_text())
    assert set(r["alive_s"]) == {"source", "detector", "depth", "vo", "observer"}
    assert 0 < r["first_frame_s"] <= r["first_pose_s"] < 120


@pytest.mark.skipif(playwright_missing() is not None, reason=str(playwright_missing()))
def test_bench_live_prints_the_pages_cost_frames_latency_and_the_slow_client(tmp_path):
    out = bronchovo("bench", "live", "--duration", "5", "--json", str(tmp_path / "l.json"))
    assert re.search(rf"observer CPU: {NUMBER} cores without the page, {NUMBER} with a browser", out)
    assert re.search(rf"frames drawn in the browser: {NUMBER} fps, \d+% of the camera's", out)
    assert re.search(rf"capture to screen, in the browser: p50 {NUMBER} / p95 {NUMBER} ms over \d+", out)
    assert re.search(r"a slow client \(300 ms a frame\) got \d+ frames; /health counts \d+ frames", out)
    r = json.loads((tmp_path / "l.json").read_text())
    assert r["with_page"]["browser"]["shown"] > 0 and r["with_page"]["slow_client_frames"] > 0
