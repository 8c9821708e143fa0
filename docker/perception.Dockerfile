# syntax=docker/dockerfile:1
# The perception image for the GPU box: the detector, depth and vo services, with CUDA-capable
# torch and GTSAM (`pip install ".[perception,loops]" -c constraints.txt`) and the shipped weights
# in /app/models.
#
# Base: python:3.11-slim-bookworm, not nvidia/cuda. torch 2.14.1's Linux x86_64 wheel on PyPI is
# the CUDA 13.0 build and brings the CUDA runtime, cuBLAS, cuDNN, NCCL ... as nvidia-* wheels, so
# the image needs only glibc >= 2.28 (bookworm has 2.36) and the driver's libcuda, which the
# NVIDIA container toolkit mounts in at run time (the host needs a driver new enough for CUDA 13).
# An nvidia/cuda base would ship a second copy of those libraries (gigabytes). The same base as
# the cart image, so the two share their bottom layers. Bookworm, because trixie renamed
# libglib2.0-0 (libglib2.0-0t64).
#
# Size: 6.86 GB uncompressed, measured (6,863,611,801 bytes, `buildah images`; du -sh 6.5G), built
# with scripts/build_images.sh on a local bookworm base of 129 MB (docs/deployment.md): the venv
# 6.1G (du -sh; the nvidia-* CUDA 13 libraries 3.2 GiB, torch 1.1 GiB, triton 0.9 GiB), libgl1 +
# libglib2.0-0 with their bookworm dependencies (Mesa, LLVM) 217 MB, weights 19 MB.
# There is no size target for this image; the GPU box is not short of disk.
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
RUN /opt/venv/bin/pip install --no-cache-dir --no-compile ".[perception,loops]" -c constraints.txt \
    && site=$(/opt/venv/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])") \
    && find "$site/numpy" "$site/scipy" -depth -type d -name tests -exec rm -rf {} + \
    && /opt/venv/bin/python -m pip uninstall --yes --quiet pip

FROM ${PYTHON_IMAGE}
ARG BRONCHOVO_REVISION=unknown
LABEL org.opencontainers.image.title="bronchovo-perception" \
      org.opencontainers.image.description="bronchovo detector, depth and vo with CUDA torch" \
      org.opencontainers.image.revision="${BRONCHOVO_REVISION}" \
      org.opencontainers.image.licenses="Apache-2.0"
# ultralytics depends on opencv-python (not headless), which shares the cv2 directory with the
# project's opencv-python-headless; if its files win, cv2 needs libGL.so.1 and libglib-2.0.
RUN apt-get update \
    && apt-get install --yes --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
# HOME and YOLO_CONFIG_DIR point into /tmp (a tmpfs; the root file system is read-only in
# compose); YOLO_OFFLINE keeps ultralytics from reaching for the network.
ENV PATH=/opt/venv/bin:$PATH \
    BRONCHOVO_REVISION=${BRONCHOVO_REVISION} \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    HOME=/tmp \
    YOLO_CONFIG_DIR=/tmp/ultralytics \
    YOLO_OFFLINE=1 \
    BRONCHOVO_MODELS=/app/models
RUN groupadd --system --gid 10001 bronchovo \
    && useradd --system --uid 10001 --gid bronchovo --no-create-home --home-dir /nonexistent \
       --shell /usr/sbin/nologin bronchovo
COPY --from=build /opt/venv /opt/venv
# The shipped weights; compose mounts BRONCHOVO_MODELS_DIR (default ./models) over them read-only,
# so weights can be swapped without a rebuild.
COPY models /app/models
# Fails the build if cv2 cannot load its libraries or the perception stack does not import.
RUN python -c "import cv2, onnxruntime, torch, torchvision; print('cv2', cv2.__version__, 'torch', torch.__version__)"
WORKDIR /app
USER 10001:10001
# Zenoh: detector 7448, depth 7449, vo 7450 (compose.yaml).
EXPOSE 7448 7449 7450
ENTRYPOINT ["python", "-m"]
CMD ["services.vo", "--help"]
