#!/usr/bin/env bash
# Fine-tune the shipped depth network on frames that come close to the wall: the run behind the
# depth model card (models/README.md).
#
#   scripts/retrain_depth_near_walls.sh [WORK_DIR]      # default data/near-walls
#
# Why: the looming cue's speed is metric through the network's depth of each feature. The first
# weights were trained on 36 s fly-throughs, which seldom reach a branch's end; a procedure that
# does, and backs out, is close to the wall just then, where the network read 2-3x too deep
# (bench navigation's procedures: retractions read at -10.9 mm/s for a true -3.5). So new training
# trees are flown for 90 s, which reach leaves and retract, and mixed with the original 1,800
# frames so that what the network knew is kept. No evaluation, validation-of-before or test tree
# is used (sim/seeds.py).
set -euo pipefail
cd "$(dirname "$0")/.."
work="${1:-data/near-walls}"
mkdir -p "$work"

render() {  # name train-seeds val-seeds duration
    [ -f "$work/$1/dataset.yaml" ] || bronchovo sim dataset --out "$work/$1" --train-seeds "$2" \
        --val-seeds "$3" --duration "$4" --every 6 --randomize
}
render orig 1000-1029 2000-2003 36
render near 1060-1071 2008-2009 90

# One dataset of both: links to the two renders' files, split by split (prefixed: names repeat).
mix="$work/mix"
for split in train val; do
    for sub in images depth; do
        mkdir -p "$mix/$sub/$split"
        for part in orig near; do
            for f in "$work/$part/$sub/$split"/*; do
                ln -sf "$(realpath "$f")" "$mix/$sub/$split/${part}_$(basename "$f")"
            done
        done
    done
done

bronchovo train depth --data "$mix" --init models/depth_unet.pt --epochs 10 --lr 1e-3 \
    --out "$work/depth_unet.pt"
