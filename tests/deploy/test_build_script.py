"""scripts/build_images.sh, checked statically: it builds nothing here (that takes ~12 minutes).

The script builds the Dockerfiles themselves with `buildah bud` and swaps only their base, so the
Dockerfiles stay the one list of COPY and RUN steps. These checks keep it that way.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "build_images.sh"
DOCKERFILES = {
    "bronchovo-cart": "docker/cart.Dockerfile",
    "bronchovo-perception": "docker/perception.Dockerfile",
}


def script() -> str:
    return SCRIPT.read_text()


def code() -> str:
    """The script without its comments."""
    return "\n".join(ln for ln in script().splitlines() if not ln.lstrip().startswith("#"))


def test_the_script_is_strict_bash_and_parses():
    text = script()
    assert text.startswith("#!/usr/bin/env bash\n")
    assert "\nset -euo pipefail\n" in text
    assert os.access(SCRIPT, os.X_OK)
    if shutil.which("bash"):
        subprocess.run(["bash", "-n", str(SCRIPT)], check=True, timeout=10)


def test_it_builds_each_dockerfile_itself_with_a_swapped_base():
    text = script()
    for name, dockerfile in DOCKERFILES.items():
        assert f"build_image {name} {dockerfile}" in text
        steps = (REPO / dockerfile).read_text()
        # Every stage must come from ${PYTHON_IMAGE}, or the swap would miss one.
        froms = re.findall(r"^FROM\s+(\S+)", steps, re.M)
        assert froms and all(f == "${PYTHON_IMAGE}" for f in froms), (dockerfile, froms)
        assert re.search(r"^ARG PYTHON_IMAGE=python:3\.11-slim-bookworm$", steps, re.M)
    assert "buildah bud" in text and '--build-arg "PYTHON_IMAGE=$BASE_IMAGE"' in text
    assert "--pull=never" in text
    # No second copy of the Dockerfiles' steps: nothing is copied or installed into an image by hand.
    assert not re.search(r"buildah (copy|add)\b|pip install", code())


def test_the_base_is_the_dockerfiles_release_with_what_they_call():
    text = script()
    assert "SUITE=bookworm" in text  # python:3.11-slim-bookworm; bookworm's python3 is 3.11
    include = re.search(r"--include=(\S+)", text).group(1).split(",")
    # python -m venv, `python`, and the official image's runtime packages.
    wanted = {"python3", "python3-venv", "python-is-python3", "ca-certificates", "netbase", "tzdata"}
    assert wanted <= set(include)
    assert "--variant=minbase" in text


def test_only_the_ca_bundle_is_mounted_and_onto_a_path_the_base_has():
    # buildah 1.28 commits an empty mount-point file for a target missing from the image.
    text = script()
    mounts = re.findall(r'--volume "([^"]+)"', text)
    assert mounts == ["$BUILD_CA_BUNDLE:/etc/ssl/certs/ca-certificates.crt:ro"]


def test_the_tags_are_the_ones_compose_runs():
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    tag = re.search(r"^TAG=.*$", code(), re.M).group(0)
    assert "^version = " in tag and "pyproject.toml" in tag, "TAG is no longer pyproject.toml's version"
    # The sed expression reads the first `version = "..."` line: that must be the project's.
    first = re.search(r'^version = "(.*)"$', (REPO / "pyproject.toml").read_text(), re.M).group(1)
    assert first == version
    images = {s["image"] for s in yaml.safe_load((REPO / "compose.yaml").read_text())["services"].values()
              if str(s.get("image", "")).startswith("bronchovo-")}  # fmt: skip
    assert images == {f"{name}:{version}" for name in DOCKERFILES}
    assert '-t "localhost/$name:$TAG"' in script()


@pytest.mark.parametrize("name", DOCKERFILES)
def test_the_measured_size_is_stated(name):
    text = (REPO / DOCKERFILES[name]).read_text()
    measured = re.search(r"Measured: (\d+) MB|Size: ([\d.]+) GB uncompressed, measured", text)
    assert measured, f"{DOCKERFILES[name]} states no measured size"
    if name == "bronchovo-cart":
        target = int(re.search(r"Size target: < (\d+) MB", text).group(1))
        assert int(measured.group(1)) < target
