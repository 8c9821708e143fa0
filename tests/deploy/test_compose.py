"""compose.yaml, the Dockerfiles and .dockerignore, checked statically: no Docker engine runs here.

Every check is a function that returns the problems it finds, with the compose model (or a
Dockerfile's text) as its argument, so the last tests can feed it broken variants and show that
each check fails when it should. Interpolation (``${VAR:-default}``) is resolved the way compose
does it, with the defaults unless a test passes an environment.
"""

from __future__ import annotations

import contextlib
import copy
import importlib
import io
import re
import shlex
import subprocess
import tomllib
from pathlib import Path

import pytest
import yaml

from shared.launcher import PIPELINE_ORDER
from shared.zenoh_config import ENV as ZENOH_ENV
from shared.zenoh_config import zenoh_settings

REPO = Path(__file__).resolve().parents[2]
DOCS = REPO / "docs" / "deployment.md"
PROFILES = {"perception", "cart", "router", "all"}
GROUPS = {
    "perception": {"detector", "depth", "vo"},
    "cart": {"observer", "recorder", "source"},
    "router": {"router"},
}
GPU_SERVICES = {"detector", "depth"}
PIPELINE = PIPELINE_ORDER  # the launcher's order: ports and who dials whom follow it
# Where deploy/zenoh/README.md puts ./secrets/zenoh in the images (its rendered configs name their
# certificate files relative to the working directory, /app).
SECRETS_MOUNT = "/app/secrets/zenoh"
TLS = {"BRONCHOVO_ZENOH_PROTOCOL": "tls"}
ZENOHD_IMAGE = "eclipse/zenoh:"
ZENOH_VERSION = "1.10.2"
BUILD_IMAGES = {
    "bronchovo-cart": "docker/cart.Dockerfile",
    "bronchovo-perception": "docker/perception.Dockerfile",
}
# The variables the code reads besides shared.zenoh_config.ENV (grep-checked below as well).
CODE_ENV_EXTRA = {"BRONCHOVO_API_TOKEN_FILE", "BRONCHOVO_API_TOKEN", "BRONCHOVO_MODELS"}


# --- loading and interpolation ----------------------------------------------------------------------

_VAR = re.compile(r"\$(?:(\$)|\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-+])([^}]*))?\}|([A-Za-z_][A-Za-z0-9_]*))")


def interpolate(text: str, env: dict[str, str]) -> str:
    """Compose's ``$$``, ``$VAR``, ``${VAR}``, ``${VAR-default}``, ``${VAR:-default}``,
    ``${VAR+replacement}`` and ``${VAR:+replacement}``."""

    def sub(m: re.Match) -> str:
        if m.group(1):
            return "$"
        name = m.group(2) or m.group(5)
        op, default = m.group(3), m.group(4) or ""
        value = env.get(name)
        if op == ":-":
            return value if value else default
        if op == "-":
            return value if value is not None else default
        if op == ":+":
            return default if value else ""
        if op == "+":
            return default if value is not None else ""
        return value or ""

    if re.search(r"\$\{[A-Za-z_][A-Za-z0-9_]*:?\?", text):
        raise ValueError(f"unsupported interpolation in {text!r}")
    return _VAR.sub(sub, text)


def variables(node) -> set[str]:
    """Every variable a compose model interpolates."""
    if isinstance(node, dict):
        return set().union(set(), *(variables(v) for v in node.values()))
    if isinstance(node, list):
        return set().union(set(), *(variables(v) for v in node))
    if isinstance(node, str):
        return {m.group(2) or m.group(5) for m in _VAR.finditer(node) if not m.group(1)}
    return set()


def resolve(node, env: dict[str, str] | None = None):
    env = env or {}
    if isinstance(node, dict):
        return {k: resolve(v, env) for k, v in node.items()}
    if isinstance(node, list):
        return [resolve(v, env) for v in node]
    if isinstance(node, str):
        return interpolate(node, env)
    return node


def load_compose(path: Path = REPO / "compose.yaml") -> dict:
    """compose.yaml with its ``include:`` files merged in, as compose builds the one project model."""
    model = yaml.safe_load(path.read_text())
    for entry in model.pop("include", []) or []:
        entry = {"path": entry} if isinstance(entry, str) else entry
        included = yaml.safe_load((path.parent / entry["path"]).read_text())
        assert (path.parent / entry.get("project_directory", Path(entry["path"]).parent)).resolve() == REPO, (
            f"{entry['path']}: relative paths must resolve from the repository root"
        )
        for section in ("services", "volumes", "secrets"):
            for name, value in (included.get(section) or {}).items():
                assert name not in (model.get(section) or {}), f"{section}.{name} defined twice"
                model.setdefault(section, {})[name] = value
    return model


@pytest.fixture(scope="module")
def compose() -> dict:
    return load_compose()


def active(model: dict, profile: str) -> dict:
    return {n: s for n, s in model["services"].items() if profile in (s.get("profiles") or [profile])}


def is_bronchovo(service: dict) -> bool:
    return str(service.get("image", "")).startswith("bronchovo-")


def is_zenohd(service: dict) -> bool:
    return str(service.get("image", "")).startswith(ZENOHD_IMAGE)


# --- what a service does on the bus -----------------------------------------------------------------

_ENDPOINT = re.compile(r"^(tcp|tls|quic|udp|ws)/(\[[^\]]+\]|[^:/]+):(\d+)$")


def endpoint(text: str) -> tuple[str, str, int]:
    m = _ENDPOINT.match(text.strip())
    if not m:
        raise ValueError(f"not a zenoh endpoint: {text!r}")
    return m.group(1), m.group(2), int(m.group(3))


def _flag_values(command: list[str], *flags: str) -> list[str]:
    return [command[i + 1] for i, arg in enumerate(command[:-1]) if arg in flags]


def bus_role(service: dict) -> dict:
    """Mode, listen ports and connect endpoints of a resolved service (bronchovo or zenohd)."""
    if is_zenohd(service):
        command = service.get("command") or []
        listen = _flag_values(command, "-l", "--listen")
        connect = _flag_values(command, "-e", "--connect")
        mode = "router"
    else:
        env = service.get("environment") or {}
        split = lambda v: [e.strip() for e in (v or "").split(",") if e.strip()]  # noqa: E731
        listen = split(env.get(ZENOH_ENV["listen"]))
        connect = split(env.get(ZENOH_ENV["connect"]))
        mode = env.get(ZENOH_ENV["mode"]) or "peer"
    return {
        "mode": mode,
        "listen": {endpoint(e)[2] for e in listen},
        "connect": [endpoint(e) for e in connect],
    }


def http_port(service: dict) -> int | None:
    ports = _flag_values(service.get("command") or [], "--http-port")
    return int(ports[0]) if ports else None


def parse_port(spec) -> tuple[str, int, int, str]:
    """(host ip, host port, container port, protocol) of a short-syntax ``ports:`` entry."""
    spec, _, proto = str(spec).partition("/")
    parts = spec.rsplit(":", 2)
    if len(parts) == 2:
        parts = ["0.0.0.0", *parts]
    if len(parts) != 3 or not parts[1].isdigit() or not parts[2].isdigit():
        raise ValueError(f"ports entry {spec!r}: give HOST_IP:HOST_PORT:CONTAINER_PORT")
    return parts[0] or "0.0.0.0", int(parts[1]), int(parts[2]), proto or "tcp"


# --- the checks -------------------------------------------------------------------------------------


def check_services(model: dict) -> list[str]:
    problems = []
    for name, service in model["services"].items():
        if "image" not in service and "build" not in service:
            problems.append(f"{name}: neither image nor build")
        profiles = set(service.get("profiles") or [])
        if not profiles:
            problems.append(f"{name}: no profiles (it would start with every profile)")
        if profiles - PROFILES:
            problems.append(f"{name}: unknown profiles {sorted(profiles - PROFILES)}")
        if "all" not in profiles:
            problems.append(f"{name}: not in profile all")
    for profile, wanted in GROUPS.items():
        if set(active(model, profile)) != wanted:
            problems.append(f"profile {profile}: {sorted(active(model, profile))}, expected {sorted(wanted)}")
    return problems


def check_builds(model: dict) -> list[str]:
    problems = []
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    builds: dict[str, dict] = {}
    for name, service in model["services"].items():
        image = str(service.get("image", ""))
        if is_zenohd(service):
            if image != ZENOHD_IMAGE + ZENOH_VERSION:
                problems.append(f"{name}: {image}, expected {ZENOHD_IMAGE}{ZENOH_VERSION} (the pinned zenoh)")
            continue
        repo_name, _, tag = image.partition(":")
        if repo_name not in BUILD_IMAGES:
            problems.append(f"{name}: image {image!r} is neither built here nor zenohd")
            continue
        if tag != version:
            problems.append(f"{name}: image tag {tag!r} is not the project version {version}")
        build = service.get("build")
        if not isinstance(build, dict):
            problems.append(f"{name}: {image} needs a build: section (compose would try to pull it)")
            continue
        dockerfile = (REPO / build["context"] / build["dockerfile"]).resolve()
        if (REPO / build["context"]).resolve() != REPO:
            problems.append(f"{name}: build context is not the repository root")
        if not dockerfile.is_file():
            problems.append(f"{name}: {build['dockerfile']} does not exist")
        elif dockerfile != (REPO / BUILD_IMAGES[repo_name]).resolve():
            problems.append(f"{name}: {image} built from {build['dockerfile']}")
        if builds.setdefault(image, build) != build:
            problems.append(f"{name}: {image} is built two different ways")
    return problems


def check_commands(model: dict) -> list[str]:
    """Each bronchovo command names its own service module and its parser accepts every flag."""
    problems = []
    for name, service in resolve(model)["services"].items():
        if not is_bronchovo(service):
            continue
        command = service.get("command") or []
        if not command or command[0] != f"services.{name}":
            problems.append(f"{name}: command should start with services.{name}, not {command[:1]}")
            continue
        module_dir = REPO / "services" / name
        if not (module_dir / "__main__.py").is_file():
            problems.append(f"{name}: services/{name}/__main__.py does not exist")
            continue
        parser = importlib.import_module(f"services.{name}.__main__").build_parser()
        try:
            with contextlib.redirect_stderr(io.StringIO()) as err:
                args = parser.parse_args(command[1:])
        except SystemExit:
            problems.append(f"{name}: {' '.join(command)}: {err.getvalue().strip().splitlines()[-1]}")
            continue
        try:
            settings = zenoh_settings(args, service.get("environment") or {})
        except Exception as exc:
            problems.append(f"{name}: zenoh settings: {exc}")
            continue
        if settings["connect"] and not any(key == "connect/retry" for key, _ in settings["cfg"]):
            problems.append(f"{name}: dials with Zenoh's slow default retry (up to 4 s after a restart)")
        weights = getattr(args, "weights", None)
        if weights and weights.startswith("/app/models/") and not (REPO / "models" / weights[12:]).is_file():
            problems.append(f"{name}: default weights {weights} are not in models/")
    return problems


def code_env_names() -> set[str]:
    names = set(ZENOH_ENV.values())
    for folder in ("shared", "services", "bronchovo"):
        for path in (REPO / folder).rglob("*.py"):
            names |= set(re.findall(r"[\"'](BRONCHOVO_[A-Z0-9_]+)[\"']", path.read_text()))
    return names


def documented_variables() -> set[str]:
    return set(re.findall(r"`(BRONCHOVO_[A-Z0-9_]+)`", DOCS.read_text())) if DOCS.is_file() else set()


def check_environment(model: dict) -> list[str]:
    """Every variable set is one the code reads; every variable interpolated is documented."""
    problems = []
    read = code_env_names()
    for name, service in model["services"].items():
        for key in service.get("environment") or {}:
            if is_bronchovo(service) and key not in read:
                problems.append(f"{name}: {key} is read by no code in shared/, services/ or bronchovo/")
            if not is_bronchovo(service) and key.startswith("BRONCHOVO_"):
                problems.append(f"{name}: {key} means nothing to {service.get('image')}")
        if isinstance(service.get("environment"), list):
            problems.append(f"{name}: environment as a mapping, please")
    for var in sorted(variables(model) - documented_variables()):
        problems.append(f"${{{var}}} is not documented in docs/deployment.md")
    return problems


def check_ports(model: dict, env: dict[str, str] | None = None) -> list[str]:
    """Host ports unique per profile; each published port is one the service listens on."""
    problems = []
    resolved = resolve(model, env)
    for name, service in resolved["services"].items():
        listening = bus_role(service)["listen"] | {http_port(service)}
        for spec in service.get("ports") or []:
            try:
                _, _, container, _ = parse_port(spec)
            except ValueError as exc:
                problems.append(f"{name}: {exc}")
                continue
            if container not in listening:
                problems.append(f"{name}: publishes {container}, which it does not listen on")
    for profile in sorted(PROFILES):
        bound: list[tuple[str, int, str, str]] = []
        for name, service in active(resolved, profile).items():
            for spec in service.get("ports") or []:
                with contextlib.suppress(ValueError):
                    ip, port, _, proto = parse_port(spec)
                    for other_ip, other_port, other_proto, other in bound:
                        same_address = ip == other_ip or "0.0.0.0" in (ip, other_ip)
                        if same_address and (port, proto) == (other_port, other_proto):
                            problems.append(
                                f"profile {profile}: host port {port} published by {other} and {name}"
                            )
                    bound.append((ip, port, proto, name))
    return problems


def check_loopback_defaults(model: dict) -> list[str]:
    """With no variables set, nothing is published beyond the host's loopback."""
    problems = []
    for name, service in resolve(model)["services"].items():
        for spec in service.get("ports") or []:
            if parse_port(spec)[0] != "127.0.0.1":
                problems.append(f"{name}: {spec} is published beyond 127.0.0.1 by default")
    return problems


def bus_links(model: dict, profile: str, env: dict[str, str] | None = None) -> tuple[list[str], list[str]]:
    """(problems, endpoints outside the profile) of the Zenoh links among a profile's services.

    Zenoh peers do not forward for each other (tried with eclipse-zenoh 1.10.2), and deploy/zenoh's
    policy judges a message by the identity of the link it came in on, so every pair of bronchovo
    services needs a direct link; and exactly one, because when both ends of a pair dial, Zenoh
    keeps one of the two links and can lose what was already on the other (the launcher's rule).
    The optional zenohd router may dial anyone.
    """
    problems, external = [], []
    services = {n: resolve(s, env or {}) for n, s in active(model, profile).items()}
    roles = {n: bus_role(s) for n, s in services.items()}
    links: dict[frozenset, int] = {}
    for name, role in roles.items():
        bronchovo = is_bronchovo(services[name])
        if bronchovo and role["mode"] != "peer":
            problems.append(f"{name}: zenoh mode {role['mode']}, expected peer (one link per pair)")
        if bronchovo and len(role["listen"]) != 1:
            problems.append(f"{name}: listens on {sorted(role['listen'])}, expected one port")
        for proto, host, port in role["connect"]:
            target = roles.get(host)
            if target is None:
                external.append(f"{name} -> {proto}/{host}:{port}")
            elif port not in target["listen"]:
                problems.append(f"{name} dials {host}:{port}, where {host} does not listen")
            elif bronchovo:
                pair = frozenset((name, host))
                links[pair] = links.get(pair, 0) + 1
    peers = sorted(n for n in services if is_bronchovo(services[n]))
    for i, a in enumerate(peers):
        for b in peers[i + 1 :]:
            count = links.get(frozenset((a, b)), 0)
            if count != 1:
                problems.append(f"{a} and {b}: {count} links, expected exactly one")
    return problems, external


def port_of(model: dict, service: str) -> int:
    (port,) = bus_role(resolve(model["services"][service]))["listen"]
    return port


def check_healthchecks(model: dict) -> list[str]:
    from bronchovo.cli import build_parser

    problems = []
    for name, service in resolve(model)["services"].items():
        test = (service.get("healthcheck") or {}).get("test")
        if not test:
            problems.append(f"{name}: no healthcheck")
            continue
        own = bus_role(service)
        if is_zenohd(service):
            hexes = {f"{p:04X}" for p in own["listen"]}
            if (
                test[0] != "CMD-SHELL"
                or "/proc/net/tcp" not in test[1]
                or not any(f":{h} " in test[1] for h in hexes)
            ):
                problems.append(f"{name}: healthcheck should probe a listening port of zenohd: {test}")
            continue
        if test[:2] != ["CMD", "bronchovo"]:
            problems.append(f"{name}: healthcheck should run the bronchovo CLI (exec form), not {test[:2]}")
            continue
        try:
            with contextlib.redirect_stderr(io.StringIO()) as err:
                args = build_parser().parse_args(test[2:])
        except SystemExit:
            problems.append(
                f"{name}: healthcheck {' '.join(test[1:])}: {err.getvalue().strip().splitlines()[-1]}"
            )
            continue
        if args.verb != "health":
            problems.append(f"{name}: healthcheck runs bronchovo {args.verb}, not bronchovo health")
            continue
        if args.services != [name]:
            problems.append(f"{name}: healthcheck asks for {args.services}")
        if args.mode != "client" or "listen/endpoints:[]" not in (args.cfg or []):
            problems.append(
                f"{name}: healthcheck should be a client that listens nowhere (the port is taken)"
            )
        dialled = [endpoint(e) for e in args.connect or []]
        if [(host, port) for _, host, port in dialled] != [(name, port) for port in sorted(own["listen"])]:
            problems.append(f"{name}: healthcheck dials {args.connect}, not the service itself")
        listen = (service.get("environment") or {}).get(ZENOH_ENV["listen"], "")
        if {proto for proto, _, _ in dialled} != {endpoint(e)[0] for e in listen.split(",") if e}:
            problems.append(f"{name}: healthcheck dials another protocol than the service listens on")
        if http_port(service) is not None and args.rest != f"http://127.0.0.1:{http_port(service)}/health":
            problems.append(f"{name}: healthcheck should GET /health on 127.0.0.1:{http_port(service)}")
    return problems


def _mounts(service: dict) -> list[tuple[str, str, bool]]:
    mounts = []
    for spec in service.get("volumes") or []:
        parts = spec.split(":")
        mounts.append((parts[0], parts[1], len(parts) > 2 and "ro" in parts[2].split(",")))
    return mounts


def _git_ignored(path: str) -> bool:
    return subprocess.run(["git", "check-ignore", "-q", path], cwd=REPO).returncode == 0


def check_storage(model: dict) -> list[str]:
    """Named volumes and secrets are declared; host paths, secrets and outputs are where they belong."""
    problems = []
    declared_volumes = set(model.get("volumes") or {})
    declared_secrets = model.get("secrets") or {}
    for name, spec in declared_secrets.items():
        path = spec.get("file", "")
        if not path.startswith("./secrets/") or not _git_ignored(path[2:]):
            problems.append(f"secret {name}: {path!r} should be a gitignored file under ./secrets/")
    for name, service in resolve(model)["services"].items():
        mounts = _mounts(service)
        for source, _, read_only in mounts:
            if not source.startswith((".", "/")) and source not in declared_volumes:
                problems.append(f"{name}: volume {source!r} is not declared")
            if source.startswith("./secrets") and not read_only:
                problems.append(f"{name}: {source} mounted writable")
        if is_bronchovo(service) and ("./secrets/zenoh", SECRETS_MOUNT, True) not in mounts:
            problems.append(f"{name}: ./secrets/zenoh is not mounted read-only at {SECRETS_MOUNT}")
        mounted_secrets = {s if isinstance(s, str) else s["source"] for s in service.get("secrets") or []}
        for secret in sorted(mounted_secrets - set(declared_secrets)):
            problems.append(f"{name}: secret {secret!r} is not declared")
        env = service.get("environment") or {}
        token_file = env.get("BRONCHOVO_API_TOKEN_FILE")
        if token_file and token_file.removeprefix("/run/secrets/") not in mounted_secrets:
            problems.append(f"{name}: BRONCHOVO_API_TOKEN_FILE={token_file} is not one of its secrets")
        if http_port(service) is not None and not token_file:
            problems.append(f"{name}: serves REST on every interface without the api token")
        targets = {target for _, target, _ in mounts}
        command = service.get("command") or []
        for out in _flag_values(command, "--out"):
            if str(Path(out).parent) not in targets:
                problems.append(f"{name}: writes {out} outside a volume")
        for spec in _flag_values(command, "--source"):
            kind, _, arg = spec.partition(":")
            if kind in ("mcap", "video", "images") and not any(arg.startswith(t + "/") for t in targets):
                problems.append(f"{name}: reads {arg} from no volume")
    return problems


def policy_identities() -> set[str]:
    """The identities (certificate CNs) that deploy/zenoh's access-control policy names."""
    template = REPO / "deploy" / "zenoh" / "service.json5"
    return set(re.findall(r"cert_common_names:\s*\[\s*\"([^\"]+)\"", template.read_text()))


def check_tls(model: dict) -> list[str]:
    """Off by default; with BRONCHOVO_ZENOH_PROTOCOL=tls every link of every bronchovo service and of
    its healthcheck is TLS, with the service's own rendered config from deploy/zenoh."""
    problems = []
    identities = policy_identities()
    for env, protocol in (({}, "tcp"), (TLS, "tls")):
        for name, service in resolve(model, env)["services"].items():
            if not is_bronchovo(service):
                continue
            environment = service.get("environment") or {}
            config = environment.get(ZENOH_ENV["config"]) or None
            expected = f"{SECRETS_MOUNT}/{name}.json5" if env else None
            if config != expected:
                problems.append(
                    f"{name}: zenoh config {config!r} with {env or 'no variables'}, expected {expected!r}"
                )
            test = (service.get("healthcheck") or {}).get("test") or []
            endpoints = [
                e
                for key in ("listen", "connect")
                for e in (environment.get(ZENOH_ENV[key]) or "").split(",")
                if e
            ]
            endpoints += _flag_values(test, "--connect")
            wrong = [e for e in endpoints if endpoint(e)[0] != protocol]
            if wrong:
                problems.append(
                    f"{name}: {wrong} with {env or 'no variables'}, expected {protocol}/ endpoints"
                )
            if env and name not in identities:
                problems.append(f"{name}: not an identity of deploy/zenoh's policy")
    return problems


def check_gpu(model: dict) -> list[str]:
    problems = []
    for name, service in model["services"].items():
        devices = (((service.get("deploy") or {}).get("resources") or {}).get("reservations") or {}).get(
            "devices"
        )
        gpu = any(
            d.get("driver") == "nvidia" and "gpu" in (d.get("capabilities") or []) and d.get("count") == 1
            for d in devices or []
        )
        if name in GPU_SERVICES and not gpu:
            problems.append(f"{name}: no reservation of one nvidia GPU")
        if name not in GPU_SERVICES and devices:
            problems.append(f"{name}: reserves devices it does not use")
        if gpu and not str(service.get("image", "")).startswith("bronchovo-perception"):
            problems.append(f"{name}: a GPU for an image without CUDA torch")
    return problems


# --- Dockerfiles and the build context ----------------------------------------------------------------


def _glob_regex(pattern: str) -> re.Pattern:
    out, i = "", 0
    while i < len(pattern):
        if pattern.startswith("**/", i):
            out, i = out + "(?:.*/)?", i + 3
        elif pattern.startswith("**", i):
            out, i = out + ".*", i + 2
        elif pattern[i] == "*":
            out, i = out + "[^/]*", i + 1
        elif pattern[i] == "?":
            out, i = out + "[^/]", i + 1
        elif pattern[i] == "[":
            end = pattern.index("]", i)
            out, i = out + pattern[i : end + 1], end + 1
        else:
            out, i = out + re.escape(pattern[i]), i + 1
    return re.compile(out + r"\Z")


def dockerignore_patterns(text: str | None = None) -> list[tuple[bool, re.Pattern]]:
    text = (REPO / ".dockerignore").read_text() if text is None else text
    patterns = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        exclude = not line.startswith("!")
        patterns.append((exclude, _glob_regex(line.lstrip("!").strip("/"))))
    return patterns


def ignored(path: str, patterns: list[tuple[bool, re.Pattern]]) -> bool:
    """Docker's rule: the last pattern that matches the path or one of its parents decides."""
    parts = path.strip("/").split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    verdict = False
    for exclude, regex in patterns:
        if any(regex.match(p) for p in prefixes):
            verdict = exclude
    return verdict


def instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with line continuations joined and comments dropped."""
    joined = re.sub(
        r"\\\n", " ", "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("#"))
    )
    return [(ln.split(None, 1)[0].upper(), ln.split(None, 1)[1]) for ln in joined.splitlines() if ln.strip()]


def check_dockerfile(name: str, text: str, patterns=None) -> list[str]:
    """A bronchovo Dockerfile: COPY sources exist and are in the build context; a slim, non-root,
    byte-code-free final stage; a pinned, cache-free install; torch only in the perception image."""
    patterns = dockerignore_patterns() if patterns is None else patterns
    problems = []
    steps = instructions(text)
    args = dict(re.match(r"(\w+)=?(.*)", a).groups() for i, a in steps if i == "ARG")
    stages = [i for i, (ins, _) in enumerate(steps) if ins == "FROM"]
    if not stages:
        return [f"{name}: no FROM"]
    final = steps[stages[-1] :]
    for ins, arg in steps:
        if ins == "FROM":
            base = interpolate(arg.split()[0], args)
            if not re.fullmatch(r"python:3\.11-slim(-\w+)?", base):
                problems.append(f"{name}: base {base}, expected python:3.11-slim*")
        if ins in ("COPY", "ADD"):
            words = arg.split()
            if words[0].startswith("--from="):
                continue
            if any(w.startswith("--") for w in words):
                problems.append(f"{name}: COPY {arg}: flags other than --from (root-owned code is the point)")
            for source in words[:-1]:
                if not (REPO / source).exists():
                    problems.append(f"{name}: COPY {source}: not in the repository")
                elif ignored(source, patterns):
                    problems.append(f"{name}: COPY {source}: excluded by .dockerignore")
        pinned = "--no-cache-dir" in arg and "-c constraints.txt" in arg
        if ins == "RUN" and "pip install" in arg and not pinned:
            problems.append(f"{name}: pip install without --no-cache-dir and -c constraints.txt")
    users = [a for i, a in final if i == "USER"]
    if not users or users[-1].split(":")[0] in ("0", "root"):
        problems.append(f"{name}: the final stage runs as root")
    final_env = " ".join(a for i, a in final if i == "ENV")
    if "PYTHONDONTWRITEBYTECODE=1" not in final_env:
        problems.append(f"{name}: the final stage does not set PYTHONDONTWRITEBYTECODE=1")
    if [a for i, a in final if i == "ENTRYPOINT"] != ['["python", "-m"]']:
        problems.append(f"{name}: ENTRYPOINT should be python -m (compose commands name the module)")
    specs = pip_install_targets(" && ".join(a for i, a in steps if i == "RUN"))
    if "cart" in name and specs != ["."]:
        problems.append(f"{name}: the cart image installs more than the core: {specs}")
    if "perception" in name:
        if specs != [".[perception,loops]"]:  # the VO runs there, and its --loops needs GTSAM
            problems.append(f"{name}: the perception image should install .[perception,loops] ({specs})")
        apt = " ".join(a for i, a in final if i == "RUN" and "apt-get install" in a)
        for package in ("libgl1", "libglib2.0-0"):
            if package not in apt.split():
                problems.append(f"{name}: {package} missing (opencv-python needs it)")
        if "BRONCHOVO_MODELS=/app/models" not in final_env:
            problems.append(f"{name}: BRONCHOVO_MODELS does not point at /app/models")
    return problems


def pip_install_targets(script: str) -> list[str]:
    """What the ``pip install`` commands of a shell script install: requirements, not options."""
    targets = []
    for command in re.findall(r"pip install ([^&;|]*)", script):
        words = iter(shlex.split(command))
        for word in words:
            if word in ("-c", "--constraint", "-r", "--requirement", "-i", "--index-url", "-f"):
                target = next(words, "")
                if word in ("-r", "--requirement"):
                    targets.append(f"-r {target}")
            elif not word.startswith("-"):
                targets.append(word)
    return targets


def size_target(text: str) -> str | None:
    m = re.search(r"Size target: < (\d+ MB)", text)
    return m.group(1) if m else None


# --- the tests on the real files -----------------------------------------------------------------------


def test_compose_parses_into_the_expected_services(compose):
    assert set(compose["services"]) == set().union(*GROUPS.values())
    assert check_services(compose) == []


def test_every_image_is_built_here_or_is_the_pinned_zenohd(compose):
    assert check_builds(compose) == []


def test_every_command_is_accepted_by_its_service_parser(compose):
    assert check_commands(compose) == []


def test_environment_is_read_by_the_code_and_variables_are_documented(compose):
    assert code_env_names() >= CODE_ENV_EXTRA, "the token and models variables are read by the code"
    assert check_environment(compose) == []


def test_ports_are_unique_per_profile_and_listened_on(compose):
    assert check_ports(compose) == []
    two_hosts = {"BRONCHOVO_PERCEPTION_PUBLISH_IP": "0.0.0.0", "BRONCHOVO_HTTP_PUBLISH": "0.0.0.0:8080"}
    assert check_ports(compose, two_hosts) == []


def test_nothing_is_published_beyond_loopback_by_default(compose):
    assert check_loopback_defaults(compose) == []


def test_the_service_ports_follow_the_pipeline_order(compose):
    ports = [port_of(compose, name) for name in PIPELINE]
    assert ports == list(range(7447, 7447 + len(PIPELINE)))


@pytest.mark.parametrize("profile", ["perception", "all"])
def test_one_link_per_pair_within_a_host(compose, profile):
    assert bus_links(compose, profile) == ([], [])


def test_between_hosts_only_the_cart_dials_and_the_gpu_box_publishes_what_it_dials(compose):
    problems, external = bus_links(compose, "cart", {"BRONCHOVO_PERCEPTION_HOST": "gpu-box"})
    assert problems == []
    dialled = {e.split("/", 1)[1] for e in external}
    perception = {port_of(compose, n) for n in GROUPS["perception"]}
    assert dialled == {f"gpu-box:{port}" for port in perception}
    assert len(external) == 3 * 3  # source, observer and recorder each dial detector, depth and vo
    published = {
        parse_port(spec)[1:3]
        for name in GROUPS["perception"]
        for spec in resolve(compose)["services"][name].get("ports", [])
    }
    assert {(port, port) for port in perception} <= published, (
        "the cart dials the numbers the GPU box publishes"
    )
    assert bus_links(compose, "perception") == ([], []), "the perception services dial nothing on the cart"


def test_the_standalone_router_dials_every_service(compose):
    problems, external = bus_links(compose, "router")
    assert problems == []
    assert sorted(external) == sorted(f"router -> tcp/{n}:{port_of(compose, n)}" for n in PIPELINE)
    problems, external = bus_links(compose, "all")
    assert problems == [] and external == []


def test_healthchecks_use_real_cli_verbs_and_dial_their_service(compose):
    assert check_healthchecks(compose) == []
    assert check_healthchecks(resolve(compose, TLS)) == []


def test_tls_is_one_variable_and_follows_deploy_zenoh(compose):
    assert check_tls(compose) == []


def test_volumes_secrets_and_outputs(compose):
    assert check_storage(compose) == []
    observer = compose["services"]["observer"]
    assert observer["environment"]["BRONCHOVO_API_TOKEN_FILE"] == "/run/secrets/api_token"
    recorder = resolve(compose)["services"]["recorder"]
    assert _flag_values(recorder["command"], "--out") == ["/recordings/session-default.mcap"]


def test_the_perception_services_reserve_the_gpu(compose):
    assert check_gpu(compose) == []


@pytest.mark.parametrize("dockerfile", sorted((REPO / "docker").glob("*.Dockerfile")), ids=lambda p: p.name)
def test_dockerfiles(dockerfile):
    assert check_dockerfile(dockerfile.name, dockerfile.read_text()) == []


def test_the_build_context_keeps_private_and_bulky_files_out():
    patterns = dockerignore_patterns()
    for path in (".git/config", "secrets/api_token", "secrets/zenoh/vo-key.pem", "recordings/session-a.mcap",
                 "input/input.mcap", "tests/deploy/test_compose.py", ".env", "runs/x/weights.pt",
                 "services/vo/__pycache__/core.cpython-311.pyc", "deploy/zenoh/service.json5"):  # fmt: skip
        assert ignored(path, patterns), path
    for path in ("pyproject.toml", "services/vo/core.py", "models/depth_unet.pt", "README.md"):
        assert not ignored(path, patterns), path


def test_the_cart_size_target_is_stated_and_documented():
    target = size_target((REPO / "docker" / "cart.Dockerfile").read_text())
    assert target, "docker/cart.Dockerfile states no size target"
    docs = DOCS.read_text()
    assert f"< {target}" in docs
    assert "not built" in docs.lower()


def test_the_cart_core_install_has_no_torch():
    core = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert not [d for d in core if re.match(r"(torch|torchvision|ultralytics)\b", d)]


def test_interpolation_follows_compose():
    env = {"SET": "x", "EMPTY": ""}
    text = "${SET:-d} ${EMPTY:-d} ${EMPTY-d} ${UNSET-d} ${UNSET} $$ $SET ${SET:+r} ${EMPTY:+r} ${EMPTY+r}"
    assert interpolate(text, env) == "x d  d  $ x r  r"
    assert variables({"a": ["${A:-1}", "$B", "$${NOT}"]}) == {"A", "B"}
    with pytest.raises(ValueError):
        interpolate("${A:?required}", env)


# --- the checks fail on broken variants -------------------------------------------------------------


def _broken(compose, change):
    model = copy.deepcopy(compose)
    change(model["services"], model)
    return model


def _set_env(service, key, value):
    return lambda s, m: s[service]["environment"].__setitem__(key, value)


BROKEN_COMPOSE = {
    "service outside all": (
        lambda s, m: s["depth"].update(profiles=["perception"]),
        check_services,
        "depth: not in profile all",
    ),
    "unknown profile": (
        lambda s, m: s["vo"].update(profiles=["perception", "gpu", "all"]),
        check_services,
        "unknown profiles ['gpu']",
    ),
    "image pulled, not built": (lambda s, m: s["recorder"].pop("build"), check_builds, "needs a build"),
    "unknown flag": (
        lambda s, m: s["recorder"]["command"].append("--no-such-flag"),
        check_commands,
        "unrecognized arguments: --no-such-flag",
    ),
    "module of another service": (
        lambda s, m: s["vo"]["command"].__setitem__(0, "services.depth"),
        check_commands,
        "should start with services.vo",
    ),
    "missing weights": (
        lambda s, m: s["detector"]["command"].__setitem__(2, "/app/models/nope.onnx"),
        check_commands,
        "not in models/",
    ),
    "slow reconnect": (
        lambda s, m: s["recorder"]["command"].__delitem__(slice(-2, None)),
        check_commands,
        "recorder: dials with Zenoh's slow default retry",
    ),
    "misspelt variable": (
        _set_env("vo", "BRONCHOVO_ZENOH_LISTNE", "tcp/0.0.0.0:7450"),
        check_environment,
        "BRONCHOVO_ZENOH_LISTNE is read by no code",
    ),
    "undocumented interpolation": (
        lambda s, m: s["vo"]["command"].append("${BRONCHOVO_NOT_IN_THE_DOCS:-x}"),
        check_environment,
        "BRONCHOVO_NOT_IN_THE_DOCS",
    ),
    "host port twice": (
        lambda s, m: s["router"]["ports"].__setitem__(0, "127.0.0.1:7448:7447"),
        check_ports,
        "host port 7448 published by",
    ),
    "published port nobody listens on": (
        lambda s, m: s["observer"]["ports"].__setitem__(0, "127.0.0.1:8080:9090"),
        check_ports,
        "publishes 9090",
    ),
    "published on every interface": (
        lambda s, m: s["observer"]["ports"].__setitem__(0, "8080:8080"),
        check_loopback_defaults,
        "beyond 127.0.0.1",
    ),
    "healthcheck with a verb that does not exist": (
        lambda s, m: s["recorder"]["healthcheck"]["test"].__setitem__(2, "healthz"),
        check_healthchecks,
        "invalid choice: 'healthz'",
    ),
    "healthcheck that would bind the service's port": (
        lambda s, m: s["detector"]["healthcheck"]["test"].__setitem__(9, 'mode:"client"'),
        check_healthchecks,
        "listens nowhere",
    ),
    "healthcheck of another service": (
        lambda s, m: s["depth"]["healthcheck"]["test"].__setitem__(3, "detector"),
        check_healthchecks,
        "asks for ['detector']",
    ),
    "healthcheck dialling another port": (
        lambda s, m: s["vo"]["healthcheck"]["test"].__setitem__(7, "tcp/vo:7449"),
        check_healthchecks,
        "not the service itself",
    ),
    "undeclared volume": (
        lambda s, m: m.pop("volumes"),
        check_storage,
        "volume 'recordings' is not declared",
    ),
    "undeclared secret": (lambda s, m: m.pop("secrets"), check_storage, "secret 'api_token' is not declared"),
    "recording outside the volume": (
        lambda s, m: s["recorder"]["command"].__setitem__(2, "/tmp/session.mcap"),
        check_storage,
        "outside a volume",
    ),
    "REST without its token": (
        lambda s, m: s["observer"]["environment"].pop("BRONCHOVO_API_TOKEN_FILE"),
        check_storage,
        "without the api token",
    ),
    "no certificates": (
        lambda s, m: s["vo"]["volumes"].remove("./secrets/zenoh:/app/secrets/zenoh:ro"),
        check_storage,
        "vo: ./secrets/zenoh is not mounted",
    ),
    "another service's identity": (
        _set_env(
            "depth", "BRONCHOVO_ZENOH_CONFIG", "${BRONCHOVO_ZENOH_PROTOCOL:+/app/secrets/zenoh/vo.json5}"
        ),
        check_tls,
        "depth: zenoh config '/app/secrets/zenoh/vo.json5'",
    ),
    "a plain tcp link under TLS": (
        _set_env(
            "vo", "BRONCHOVO_ZENOH_CONNECT", "tcp/detector:7448,${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/depth:7449"
        ),
        check_tls,
        "vo: ['tcp/detector:7448']",
    ),
    "a config without TLS": (
        _set_env("source", "BRONCHOVO_ZENOH_CONFIG", "/app/secrets/zenoh/source.json5"),
        check_tls,
        "source: zenoh config '/app/secrets/zenoh/source.json5' with no variables",
    ),
    "no GPU for the detector": (
        lambda s, m: s["detector"].pop("deploy"),
        check_gpu,
        "detector: no reservation",
    ),
}


@pytest.mark.parametrize("case", BROKEN_COMPOSE)
def test_a_broken_compose_file_is_caught(compose, case):
    change, check, expected = BROKEN_COMPOSE[case]
    assert check(compose) == [], "the real file passes"
    problems = check(_broken(compose, change))
    assert any(expected in p for p in problems), problems


BROKEN_BUS = {
    "a pair without a link": (
        _set_env("vo", "BRONCHOVO_ZENOH_CONNECT", "tcp/detector:7448"),
        "depth and vo: 0 links",
    ),
    "a pair dialling both ways": (
        _set_env("detector", "BRONCHOVO_ZENOH_CONNECT", "tcp/depth:7449"),
        "depth and detector: 2 links",
    ),
    "a dial to a port nobody listens on": (
        _set_env("depth", "BRONCHOVO_ZENOH_CONNECT", "tcp/detector:7447"),
        "depth dials detector:7447, where detector does not listen",
    ),
    "a router among the peers": (_set_env("vo", "BRONCHOVO_ZENOH_MODE", "router"), "vo: zenoh mode router"),
}


@pytest.mark.parametrize("case", BROKEN_BUS)
def test_a_broken_bus_is_caught(compose, case):
    change, expected = BROKEN_BUS[case]
    problems, _ = bus_links(_broken(compose, change), "perception")
    assert any(expected in p for p in problems), problems


BROKEN_DOCKERFILE = {
    "cart with torch": (
        "cart.Dockerfile",
        ". -c constraints.txt \\",
        ". torch -c constraints.txt \\",
        "more than the core",
    ),
    "cart with the perception extra": (
        "cart.Dockerfile",
        "install --no-cache-dir --no-compile . ",
        'install --no-cache-dir --no-compile ".[perception]" ',
        "more than the core",
    ),
    "missing COPY source": (
        "cart.Dockerfile",
        "COPY sim ./sim",
        "COPY simulator ./sim",
        "COPY simulator: not in",
    ),
    "COPY of an ignored path": (
        "cart.Dockerfile",
        "COPY sim ./sim",
        "COPY tests ./tests",
        "excluded by .dockerignore",
    ),
    "root": ("cart.Dockerfile", "USER 10001:10001", "USER root", "runs as root"),
    "byte-code": (
        "cart.Dockerfile",
        "    PYTHONDONTWRITEBYTECODE=1 \\\n    PYTHONUNBUFFERED",
        "    PYTHONUNBUFFERED",
        "PYTHONDONTWRITEBYTECODE",
    ),
    "pip cache": ("perception.Dockerfile", "pip install --no-cache-dir", "pip install", "--no-cache-dir"),
    "no libGL": ("perception.Dockerfile", "libgl1 libglib2.0-0", "libglib2.0-0", "libgl1 missing"),
}


@pytest.mark.parametrize("case", BROKEN_DOCKERFILE)
def test_a_broken_dockerfile_is_caught(case):
    name, old, new, expected = BROKEN_DOCKERFILE[case]
    text = (REPO / "docker" / name).read_text()
    assert old in text, f"the mutation no longer applies to {name}"
    problems = check_dockerfile(name, text.replace(old, new, 1))
    assert any(expected in p for p in problems), problems
