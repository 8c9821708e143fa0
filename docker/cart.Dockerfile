# syntax=docker/dockerfile:1
# The slim cart-PC image: source, observer (with REST) and recorder. The core install only
# (`pip install . -c constraints.txt`): no torch, no ultralytics, no simulator.
#
# Size target: < 600 MB uncompressed (`docker image ls`). Measured: 584 MB (583,833,634 bytes,
# `buildah images`; du -sh of the root file system 572M), built with scripts/build_images.sh on a
# local Debian bookworm base of 129 MB that stands in for python:3.11-slim-bookworm
# (docs/deployment.md). The venv is 439M (du -sh): opencv-python-headless, scipy, numpy,
# foxglove-sdk and eclipse-zenoh are most of it; byte-code, numpy's and scipy's own test suites
# and pip are left out.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
WORKDIR /src
COPY pyproject.toml constraints.txt README.md ./
COPY bronchovo ./bronchovo
COPY shared ./shared
COPY services ./services
COPY sim ./sim
COPY evaluation ./evaluation
# --no-compile: no .pyc (the runtime does not write them either); then drop what no service runs.
# The build fails if anything pulled torch in: the cart PC is small and has no GPU.
RUN /opt/venv/bin/pip install --no-cache-dir --no-compile . -c constraints.txt \
    && site=$(/opt/venv/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])") \
    && find "$site/numpy" "$site/scipy" -depth -type d -name tests -exec rm -rf {} + \
    && /opt/venv/bin/python -m pip uninstall --yes --quiet pip setuptools \
    && /opt/venv/bin/python -c "import importlib.util as u, sys; sys.exit('torch got in' if u.find_spec('torch') else 0)"

FROM ${PYTHON_IMAGE}
ARG BRONCHOVO_REVISION=unknown
LABEL org.opencontainers.image.title="bronchovo-cart" \
      org.opencontainers.image.description="bronchovo source, observer (REST) and recorder; no torch" \
      org.opencontainers.image.revision="${BRONCHOVO_REVISION}" \
      org.opencontainers.image.licenses="Apache-2.0"
ENV PATH=/opt/venv/bin:$PATH \
    BRONCHOVO_REVISION=${BRONCHOVO_REVISION} \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    HOME=/tmp
# A fixed uid, so host directories and secret files can be granted to it (docs/deployment.md).
RUN groupadd --system --gid 10001 bronchovo \
    && useradd --system --uid 10001 --gid bronchovo --no-create-home --home-dir /nonexistent \
       --shell /usr/sbin/nologin bronchovo \
    && install -d -o bronchovo -g bronchovo /recordings /state \
    && install -d /input
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
USER 10001:10001
# Zenoh: source 7447, observer 7451, recorder 7452 (compose.yaml); REST 8080.
EXPOSE 7447 7451 7452 8080
ENTRYPOINT ["python", "-m"]
CMD ["services.observer", "--help"]
