#!/usr/bin/env bash
# Build bronchovo's two images (docker/cart.Dockerfile, docker/perception.Dockerfile) with buildah,
# on a host that has no Docker engine and cannot pull from Docker Hub.
#
# The Dockerfiles stay the single source of truth: they are built as they are with `buildah bud`;
# only their base image is swapped (--build-arg PYTHON_IMAGE=...) for a local one, made here from
# Debian's own packages with debootstrap, because python:3.11-slim-bookworm cannot be pulled.
# docs/deployment.md ("Building the images without Docker Hub") says what differs and why.
#
# Usage (as root; needs buildah and debootstrap: apt-get install buildah debootstrap):
#   scripts/build_images.sh                    # base (if missing), cart, perception
#   scripts/build_images.sh cart               # base (if missing) and cart only
#   REBUILD_BASE=1 scripts/build_images.sh     # debootstrap the base again (new security updates)
#   NO_CACHE=1 scripts/build_images.sh         # ignore buildah's layer cache (a cold build)
#
# Re-runs are cheap only when nothing changed: the base is kept, and `--layers` reuses every step
# whose inputs are the same. A change to any copied source re-runs pip install and all after it;
# a new revision label (every commit, or a dirty tree) re-runs the final stage's RUN steps. The
# superseded layers stay as dangling images (the perception ones are GBs): `buildah rmi --prune`.
#
# Settings (environment):
#   DEBIAN_MIRROR, DEBIAN_SECURITY_MIRROR  where debootstrap and apt fetch from
#   BASE_IMAGE          the local base (default localhost/bronchovo-base:bookworm)
#   TAG                 image tag (default: the version in pyproject.toml, as compose.yaml names it)
#   BRONCHOVO_REVISION  the revision label (default: `git describe --always --dirty`, else "unknown")
#   BUILD_CA_BUNDLE     the CA bundle pip trusts during the build (default: $PIP_CERT, else
#                       the host's /etc/ssl/certs/ca-certificates.crt); bind-mounted, never committed
#   BUILDAH_ISOLATION   RUN isolation (default chroot: the OCI runtimes fail here, see the docs)
#   BUILD_NETWORK       RUN network (default host: no CNI/netavark setup is needed)
set -euo pipefail

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"

SUITE=bookworm  # python:3.11-slim-bookworm's release; its python3 is 3.11
DEBIAN_MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
DEBIAN_SECURITY_MIRROR=${DEBIAN_SECURITY_MIRROR:-http://deb.debian.org/debian-security}
BASE_IMAGE=${BASE_IMAGE:-localhost/bronchovo-base:$SUITE}
TAG=${TAG:-$(sed -n 's/^version = "\(.*\)"/\1/p' pyproject.toml | head -n 1)}
BRONCHOVO_REVISION=${BRONCHOVO_REVISION:-$(git describe --always --dirty 2>/dev/null || echo unknown)}
BUILD_CA_BUNDLE=${BUILD_CA_BUNDLE:-${PIP_CERT:-/etc/ssl/certs/ca-certificates.crt}}
ISOLATION=${BUILDAH_ISOLATION:-chroot}
NETWORK=${BUILD_NETWORK:-host}
BASE_WORK=bronchovo-base-work  # the working container's name, so a failed run's leftover is found

targets=("$@")
[[ ${#targets[@]} -gt 0 ]] || targets=(cart perception)
for t in "${targets[@]}"; do
    [[ $t == cart || $t == perception || $t == base ]] || { echo "unknown target: $t" >&2; exit 2; }
done

[[ $(id -u) == 0 ]] || { echo "run as root (debootstrap and buildah's overlay storage need it)" >&2; exit 1; }
for tool in buildah debootstrap; do
    command -v "$tool" >/dev/null || { echo "$tool missing: apt-get install buildah debootstrap" >&2; exit 1; }
done

cleanup() {
    # A base build that failed half-way leaves its working container (and its mount) behind.
    buildah rm "$BASE_WORK" >/dev/null 2>&1 || true
}
trap cleanup EXIT

log() { printf '\n=== %s  [%s]\n' "$*" "$(date +%T)"; }

# --- the base: what python:3.11-slim-bookworm provides, from Debian's packages ----------------------

build_base() {
    if [[ ${REBUILD_BASE:-0} != 1 ]] && buildah inspect --type image "$BASE_IMAGE" >/dev/null 2>&1; then
        log "base $BASE_IMAGE exists (REBUILD_BASE=1 makes it again)"
        return
    fi
    log "base $BASE_IMAGE: debootstrap --variant=minbase $SUITE"
    buildah rm "$BASE_WORK" >/dev/null 2>&1 || true
    buildah from --name "$BASE_WORK" scratch >/dev/null
    local root
    root=$(buildah mount "$BASE_WORK")
    # What the official image has on top of debian:bookworm-slim, with Debian's python instead of
    # one compiled into /usr/local: ca-certificates, netbase and tzdata (its runtime packages),
    # python3 3.11, python3-venv (the Dockerfiles' first step is `python -m venv`) and
    # python-is-python3 (their RUN steps and ENTRYPOINT call `python`, not `python3`).
    debootstrap --variant=minbase --include=ca-certificates,netbase,tzdata,python3,python3-venv,python-is-python3 \
        "$SUITE" "$root" "$DEBIAN_MIRROR"

    # debian:bookworm-slim's apt sources (deb822), so the perception image's apt-get sees the
    # security and point-release updates too.
    rm -f "$root/etc/apt/sources.list"
    cat >"$root/etc/apt/sources.list.d/debian.sources" <<EOF
Types: deb
URIs: $DEBIAN_MIRROR
Suites: $SUITE $SUITE-updates
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg

Types: deb
URIs: $DEBIAN_SECURITY_MIRROR
Suites: $SUITE-security
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
    # debian:*-slim's dpkg and apt settings (debuerreotype's): no docs, man pages or translations,
    # and apt leaves no package cache behind. Later apt-get installs (libgl1 in perception) honour them.
    cat >"$root/etc/dpkg/dpkg.cfg.d/docker" <<'EOF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/groff/*
path-exclude /usr/share/info/*
path-exclude /usr/share/linda/*
path-exclude /usr/share/lintian/*
path-exclude /usr/share/locale/*
path-exclude /usr/share/man/*
EOF
    cat >"$root/etc/apt/apt.conf.d/docker-clean" <<'EOF'
DPkg::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
APT::Update::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
Dir::Cache::pkgcache "";
Dir::Cache::srcpkgcache "";
EOF
    echo 'Acquire::Languages "none";' >"$root/etc/apt/apt.conf.d/docker-no-languages"
    printf 'Apt::AutoRemove::SuggestsImportant "false";\n' >"$root/etc/apt/apt.conf.d/docker-autoremove-suggests"

    # The security updates that came out after the point release (the official image is rebuilt
    # with them), then the same cleaning as a slim image.
    buildah run --isolation "$ISOLATION" --network "$NETWORK" "$BASE_WORK" -- sh -ec '
        export DEBIAN_FRONTEND=noninteractive
        apt-get update
        apt-get upgrade --yes
        apt-get clean
        rm -rf /var/lib/apt/lists/*'
    find "$root/usr/share/doc" -mindepth 1 -not -name copyright -not -type d -delete
    find "$root/usr/share/doc" -mindepth 1 -type d -empty -delete
    rm -rf "$root"/usr/share/{groff,info,linda,lintian,locale,man}/*
    # Host leftovers and logs: debootstrap copies the host's resolv.conf and hostname (buildah and
    # podman provide their own at run time); logs and -old files only add bytes.
    rm -f "$root"/etc/resolv.conf "$root"/etc/hostname
    rm -rf "$root"/var/log/* "$root"/var/cache/debconf/*-old "$root"/var/lib/dpkg/*-old \
        "$root"/var/cache/ldconfig/aux-cache "$root"/debootstrap
    buildah umount "$BASE_WORK" >/dev/null

    # python:3.11-slim's config: C.UTF-8, the usual PATH, python as the default command.
    buildah config \
        --env LANG=C.UTF-8 \
        --env PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
        --cmd python3 \
        --os linux --arch amd64 \
        --label org.opencontainers.image.title=bronchovo-base \
        --label "org.opencontainers.image.description=Debian $SUITE minbase with python3 3.11 (stands in for python:3.11-slim-$SUITE)" \
        "$BASE_WORK"
    buildah commit --rm "$BASE_WORK" "$BASE_IMAGE"
}

# --- the two images: the Dockerfiles as they are ------------------------------------------------------

build_image() {  # name dockerfile
    local name=$1 dockerfile=$2
    log "$name: buildah bud -f $dockerfile"
    # pip inside the build fetches from PyPI directly. The one thing it needs from this host is the
    # CA bundle: on a host behind a TLS-inspecting proxy (this one) the proxy's certificate is in
    # it. Debian's pip (the venv's, from python3-pip-whl) trusts /etc/ssl/certs/ca-certificates.crt
    # rather than certifi, so the host bundle is bind-mounted over the image's own for the RUN
    # steps only; the committed layers keep Debian's bundle. The target exists in the base, so the
    # mount leaves no mount-point file behind (buildah 1.28 would commit an empty one, as it did
    # for an /etc/pip.conf mount: that is why no pip.conf is passed).
    local volumes=()
    [[ -f $BUILD_CA_BUNDLE ]] && volumes+=(--volume "$BUILD_CA_BUNDLE:/etc/ssl/certs/ca-certificates.crt:ro")
    local cache=(--layers)
    [[ ${NO_CACHE:-0} == 1 ]] && cache=(--layers --no-cache)
    # --pull=never: the base is local, and nothing may be fetched from an image registry.
    buildah bud \
        --isolation "$ISOLATION" --network "$NETWORK" --pull=never "${cache[@]}" \
        --build-arg "PYTHON_IMAGE=$BASE_IMAGE" \
        --build-arg "BRONCHOVO_REVISION=$BRONCHOVO_REVISION" \
        ${volumes[@]+"${volumes[@]}"} \
        -f "$dockerfile" -t "localhost/$name:$TAG" .
}

# The cart image must not hold torch: the Dockerfile's last build-stage step already fails if the
# venv can import it; this looks at the committed image's files as well.
check_no_torch() {  # image
    local ctr mnt found
    ctr=$(buildah from --pull=never "$1")
    mnt=$(buildah mount "$ctr")
    # Distributions and top-level packages only (shared/torch_device.py is bronchovo's own, torch-free).
    found=$(find "$mnt"/opt/venv/lib/python3*/site-packages -maxdepth 1 \( -iname torch -o -iname 'torch-*' \
        -o -iname 'torchvision*' -o -iname 'nvidia*' -o -iname 'triton*' -o -iname 'ultralytics*' \) -print -quit)
    buildah umount "$ctr" >/dev/null
    buildah rm "$ctr" >/dev/null
    if [[ -n $found ]]; then echo "torch/CUDA files in $1: ${found#"$mnt"}" >&2; exit 1; fi
    echo "no torch, nvidia-* or ultralytics files in $1"
}

report_size() {  # image
    local ctr mnt
    ctr=$(buildah from --pull=never "$1")
    mnt=$(buildah mount "$ctr")
    # Two ways, as docs/deployment.md reports them: the files' own bytes in MB (10^6, the unit of
    # `docker image ls` and `buildah images`) and du -sh's allocated blocks in MiB/GiB.
    printf '%s: %s MB of files (du --apparent-size); du -sh %s; /opt/venv: du -sh %s\n' "$1" \
        "$(( $(du -s --apparent-size -B1 --one-file-system "$mnt" | cut -f1) / 1000000 ))" \
        "$(du -sh --one-file-system "$mnt" | cut -f1)" "$(du -sh "$mnt/opt/venv" 2>/dev/null | cut -f1 || echo -)"
    buildah umount "$ctr" >/dev/null
    buildah rm "$ctr" >/dev/null
}

start=$SECONDS
build_base
for t in "${targets[@]}"; do
    case $t in
        cart) build_image bronchovo-cart docker/cart.Dockerfile
              check_no_torch "localhost/bronchovo-cart:$TAG" ;;
        perception) build_image bronchovo-perception docker/perception.Dockerfile ;;
    esac
done

log "sizes"
buildah images --filter reference='localhost/bronchovo-*'
for t in "${targets[@]}"; do
    [[ $t == base ]] || report_size "localhost/bronchovo-$t:$TAG"
done
report_size "$BASE_IMAGE"
echo "total: $((SECONDS - start)) s"
