# syntax=docker/dockerfile:1
# The slim cart-PC image: source, observer (with REST) and recorder. The core install only
# (`pip install . -c constraints.txt`): no torch, no ultralytics, no simulator.
#
# Size target: < 600 MB uncompressed (`docker image ls`). Estimate, measured here without a
# Docker engine (docs/deployment.md): python:3.11-slim-bookworm ~130 MB + the core closure
# installed into a venv 439 MB (26 wheels, 156 MB downloaded; opencv-python-headless 169 MB,
# scipy 114 MB, numpy 57 MB, foxglove-sdk 56 MB, eclipse-zenoh 34 MB unpacked), after leaving
# out byte-code, numpy's and scipy's own test suites and pip = ~570 MB. Not built here.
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
    && install -d -o bronchovo -g bronchovo /recordings \
    && install -d /input
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
USER 10001:10001
# Zenoh: source 7447, observer 7451, recorder 7452 (compose.yaml); REST 8080.
EXPOSE 7447 7451 7452 8080
ENTRYPOINT ["python", "-m"]
CMD ["services.observer", "--help"]
