"""Which simulator seeds are for what. A seed is one airway tree and one fly-through.

Nothing trained may ever see an evaluation or test seed; model selection
(ultralytics' best.pt) sees the validation seeds, so held-out figures come
from the test seeds.
"""

EVALUATION = range(0, 1000)  # Table I, heading error, the demo
TRAIN = range(1000, 2000)
VALIDATION = range(2000, 2500)
TEST = range(2500, 3000)  # held-out detector and depth metrics
UNLABELLED = range(3000, 4000)  # frames whose labels are withheld, for pseudo-labelling


def check_disjoint(train: list[int], held_out: list[int]) -> None:
    overlap = sorted(set(train) & set(held_out))
    if overlap:
        from shared.errors import ConfigError

        raise ConfigError(f"seeds {overlap[:5]} are both trained on and held out")


def parse_seeds(text: str) -> list[int]:
    """``"0-9,20"`` -> [0, 1, ..., 9, 20]."""
    from shared.errors import BronchovoError

    seeds: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                lo, hi = part.split("-")
                seeds += list(range(int(lo), int(hi) + 1))
            elif part.strip():
                seeds.append(int(part))
    except ValueError:
        raise BronchovoError(f"seeds {text!r}: expected e.g. 0-9,20") from None
    return seeds
