"""Write constraints.txt: the installed dependency closure of bronchovo[all,dev], pinned.

Run it after changing a dependency in pyproject.toml and installing it:
    python scripts/pin_constraints.py > constraints.txt
"""

from __future__ import annotations

import importlib.metadata as md
import re

from packaging.markers import default_environment
from packaging.requirements import Requirement

EXTRAS = ("all", "dev", "observer", "perception", "sim")


def closure() -> dict[str, str]:
    seen: dict[str, str] = {}
    env = default_environment()

    def walk(name: str, extras: tuple[str, ...] = ()) -> None:
        key = re.sub(r"[-_.]+", "-", name).lower()
        if key in seen and not extras:
            return
        try:
            dist = md.distribution(name)
        except md.PackageNotFoundError:
            return
        seen[key] = dist.version
        for line in dist.requires or []:
            req = Requirement(line)
            if req.marker is None or any(req.marker.evaluate(env | {"extra": e}) for e in ("", *extras)):
                walk(req.name, tuple(req.extras))

    walk("bronchovo", EXTRAS)
    seen.pop("bronchovo", None)
    return seen


if __name__ == "__main__":
    print("# The whole dependency closure of bronchovo[all,dev], pinned: the README's install command")
    print("# passes this file with -c so that every install resolves to the same environment.")
    print("# Regenerate with: python scripts/pin_constraints.py > constraints.txt")
    for name, version in sorted(closure().items()):
        print(f"{name}=={version}")
