#!/usr/bin/env bash
# Fine-tune the shipped detector and depth network toward what real bronchoscope video shows
# (`sim ... --artefacts`: soft focus, smear, low contrast and colour cast, specular flecks, bubbles,
# mucus, fluid, noise, compression), then score the old and new weights on held-out test trees,
# with and without the artefacts. This is the run behind the model cards (models/README.md).
#
#   scripts/retrain_real_appearance.sh [WORK_DIR]      # default data/real-appearance
#
# Half the new training trees are rendered with the artefacts and half without, so the clean look
# the weights already know is kept; none is an evaluation, validation-of-before or test tree
# (sim/seeds.py). The processor's layout (black mask, text) is not trained on: the source crops it
# away (--fov auto), and bench clinical tests layouts no model has seen.
set -euo pipefail
cd "$(dirname "$0")/.."
work="${1:-data/real-appearance}"
mkdir -p "$work"

render() {  # name train-seeds val-seeds [--artefacts]
    [ -f "$work/$1/dataset.yaml" ] || bronchovo sim dataset --out "$work/$1" --train-seeds "$2" \
        --val-seeds "$3" --duration 36 --every 6 ${4:-}
}
render art 1030-1044 2004-2005 --artefacts
render clean 1045-1059 2006-2007
render test-art 2500-2503 "" --artefacts
render test-clean 2500-2503 ""

# One dataset of both looks: links to the two renders' files, split by split.
mix="$work/mix"
for split in train val; do
    for sub in images labels depth; do
        mkdir -p "$mix/$sub/$split"
        for part in art clean; do
            for f in "$work/$part/$sub/$split"/*; do ln -sf "$(realpath "$f")" "$mix/$sub/$split/"; done
        done
    done
done
printf 'path: %s\ntrain: images/train\nval: images/val\nnames:\n  0: lumen\n' "$(realpath "$mix")" >"$mix/dataset.yaml"

bronchovo train detector --data "$mix/dataset.yaml" --init models/lumen_yolov8n.pt --epochs 6 \
    --out "$work/lumen_yolov8n.pt" --runs "$work/runs"
bronchovo train depth --data "$mix" --init models/depth_unet.pt --epochs 4 --lr 5e-4 \
    --out "$work/depth_unet.pt"

# Held-out test trees 2500-2503, old weights against new, each look.
for look in clean art; do
    printf 'path: %s\ntrain: images/train\nval: images/train\nnames:\n  0: lumen\n' \
        "$(realpath "$work/test-$look")" >"$work/test-$look/test.yaml"
done
python - "$work" <<'EOF'
import json
import sys
from pathlib import Path

import numpy as np

from services.depth.network import DepthPairs, evaluate, load_depth_net
from services.detector.training import validate

work = Path(sys.argv[1])
result = {}
for look in ("clean", "art"):
    data = work / f"test-{look}"
    for name, det, depth in (
        ("shipped", "models/lumen_yolov8n.pt", "models/depth_unet.pt"),
        ("fine-tuned", work / "lumen_yolov8n.pt", work / "depth_unet.pt"),
    ):
        row = {"detector": validate(det, data / "test.yaml")}
        row["depth"] = evaluate(load_depth_net(depth, threads=2), DepthPairs(data, "train"))
        result[f"{look}/{name}"] = row
        d, m = row["detector"], row["depth"]["metric"]
        print(
            f"test trees 2500-2503 {look:>5} {name:>10}: mAP50 {d['map50']:.3f} mAP50-95 {d['map50_95']:.3f} "
            f"P {d['precision']:.3f} R {d['recall']:.3f} | depth AbsRel {m['abs_rel']:.3f} "
            f"RMSE {m['rmse_mm']:.2f} mm d<1.25 {m['delta_1_25']:.3f}"
        )
(work / "test_metrics.json").write_text(json.dumps(result, indent=2))
EOF
