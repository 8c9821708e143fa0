"""compose.yaml and the Dockerfiles, checked statically (no Docker engine runs here)."""

import re
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]


def test_compose_parses_and_every_build_has_its_dockerfile():
    compose = yaml.safe_load((REPO / "compose.yaml").read_text())
    assert compose["services"]
    for name, service in compose["services"].items():
        assert "image" in service or "build" in service, name
        if "build" in service:
            assert (REPO / service["build"]["context"] / service["build"]["dockerfile"]).is_file()
        module = service["command"][0]
        assert (REPO / module.replace(".", "/") / "__main__.py").is_file(), f"{name}: {module}"


def test_every_dockerfile_copy_source_exists():
    for dockerfile in (REPO / "docker").glob("*Dockerfile"):
        for line in dockerfile.read_text().splitlines():
            match = re.match(r"^COPY\s+(?!--from)(.+)\s+\S+$", line.strip())
            if match:
                for source in match.group(1).split():
                    assert (REPO / source).exists(), f"{dockerfile.name}: COPY {source} is missing"
