# The MLLM-powered AEB service (the slow path), CPU build. Carries torch and transformers.
#   docker build -f docker/mllm.Dockerfile -t dual-aeb/mllm .
# For a CUDA machine, pass the wheel index of your CUDA version:
#   --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu124
FROM python:3.11-slim

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
# torch first, from the index that fits the hardware (an unpinned torch pulls a CUDA build)
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"
COPY pyproject.toml README.md ./
COPY proto ./proto
COPY services ./services
COPY gateway ./gateway
COPY cli ./cli
RUN pip install ".[mllm]" \
    && groupadd --system --gid 10001 aeb \
    && useradd --system --uid 10001 --gid 10001 --no-create-home aeb \
    && mkdir -p /var/cache/dual-aeb && chown 10001:10001 /var/cache/dual-aeb
USER 10001:10001

# configuration by environment: every MLLMSettings field as DUAL_AEB_MLLM_<NAME>;
# without DUAL_AEB_MLLM_MODEL the package's shipped default model serves (an untrained tiny
# model is built into the cache on first start only where the package ships none)
ENV DUAL_AEB_MLLM_HOST=0.0.0.0 DUAL_AEB_MLLM_PORT=8102 \
    DUAL_AEB_MLLM_CACHE_DIR=/var/cache/dual-aeb
VOLUME /var/cache/dual-aeb
EXPOSE 8102
HEALTHCHECK --interval=10s --timeout=3s --start-period=300s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8102/readyz', timeout=2)"]
CMD ["dual-aeb", "serve", "mllm"]
