import json

import cv2
import numpy as np

from shared.depth_png import depth_from_png
from shared.errors import EXIT_CONFIG
from shared.trajectory import read_tum
from tests.helpers import run_cli


def test_sim_sequence_writes_every_output(tmp_path):
    out = tmp_path / "seq"
    result = run_cli(
        "sim",
        "sequence",
        "--seed",
        "3",
        "--duration",
        "4",
        "--fps",
        "10",
        "--size",
        "96x80",
        "--out",
        str(out),
        "--em-jitter-mm",
        "0.7",
        "--em-dropout",
        "0.2",
    )
    assert result.returncode == 0, result.stderr
    frames = sorted((out / "frames").glob("*.png"))
    depths = sorted((out / "depth").glob("*.png"))
    assert len(frames) == len(depths) == 40
    assert cv2.imread(str(frames[0])).shape == (80, 96, 3)
    depth = depth_from_png(cv2.imread(str(depths[0]), cv2.IMREAD_UNCHANGED))
    assert depth.dtype == np.float32 and 5 < np.median(depth) < 200
    truth = read_tum(out / "groundtruth.tum")
    assert len(truth) == 40 and truth.t_s[1] == 0.1
    em = read_tum(out / "em.tum")
    assert 20 <= len(em) < 40
    index = np.searchsorted(truth.t_s, em.t_s)
    jitter = em.positions_xyz - truth.positions_xyz[index]
    assert 0.4 < jitter.std() < 1.0  # about 0.7 mm, as asked
    lumens = [json.loads(line) for line in (out / "lumens.jsonl").read_text().splitlines()]
    assert [row["seq"] for row in lumens] == list(range(40))
    assert sum(len(row["lumens"]) for row in lumens) > 10
    intrinsics = json.loads((out / "intrinsics.json").read_text())
    assert intrinsics["width"] == 96 and intrinsics["depth_scale_mm"] == 0.01
    meta = json.loads((out / "meta.json").read_text())
    assert meta["tree"]["generations"] >= 7


def test_bad_sim_arguments_are_one_clear_error(tmp_path):
    result = run_cli("sim", "sequence", "--size", "big", "--out", str(tmp_path))
    assert result.returncode == EXIT_CONFIG and "expected WxH" in result.stderr


def test_sim_dataset_is_ultralytics_ready_with_depth_pairs(tmp_path):
    out = tmp_path / "ds"
    result = run_cli(
        "sim",
        "dataset",
        "--out",
        str(out),
        "--train-seeds",
        "31",
        "--val-seeds",
        "32",
        "--duration",
        "6",
        "--every",
        "3",
        "--size",
        "96x96",
        "--generations",
        "4",
    )
    assert result.returncode == 0, result.stderr
    assert "train: images/train" in (out / "dataset.yaml").read_text()
    for split in ("train", "val"):
        images = sorted((out / "images" / split).glob("*.png"))
        assert len(images) == 20
        for image in images:
            assert (out / "labels" / split / f"{image.stem}.txt").exists()
            assert (out / "depth" / split / image.name).exists()
    rows = [
        line.split() for p in (out / "labels" / "train").glob("*.txt") for line in p.read_text().splitlines()
    ]
    assert rows and all(r[0] == "0" and len(r) == 5 for r in rows)
    values = np.array([[float(v) for v in r[1:]] for r in rows])
    assert ((values > 0) & (values <= 1)).all()


def test_sim_preview_writes_a_contact_sheet(tmp_path):
    result = run_cli(
        "sim",
        "preview",
        "--out",
        str(tmp_path / "sheet.png"),
        "--seeds",
        "31",
        "--per-seed",
        "3",
        "--duration",
        "6",
        "--size",
        "64x64",
        "--generations",
        "4",
        "--boxes",
    )
    assert result.returncode == 0, result.stderr
    assert cv2.imread(str(tmp_path / "sheet.png")).shape == (64, 192, 3)
