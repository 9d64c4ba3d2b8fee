# One image for the API, the workers and the Ray nodes of Drive Anywhere Lab.
#
#   CPU (default): docker build -t dalab:latest .
#   CUDA:          docker build -t dalab:cuda --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 .
#                  (run with the NVIDIA container toolkit: docker run --gpus all ...; the host provides the
#                  driver, the CUDA wheels of torch bring their own runtime)
ARG PYTHON_VERSION=3.11

FROM python:${PYTHON_VERSION}-slim AS build
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG EXTRAS=service,ray
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/dalab/bin:$PATH
# torch first, from the chosen index: left to the project's open range, pip would pick a multi-GB
# CUDA build even for the CPU image.
RUN python -m venv /opt/dalab \
    && pip install --no-cache-dir "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"
WORKDIR /src
COPY pyproject.toml README.md ./
COPY da_engine ./da_engine
COPY service ./service
COPY prompts ./prompts
COPY bench ./bench
# The project itself (a local path, nothing to pin); its dependencies' ranges live in pyproject.toml.
# hadolint ignore=DL3013
RUN pip install --no-cache-dir ".[${EXTRAS}]"

FROM python:${PYTHON_VERSION}-slim
# /data holds the SQLite file (when no DA_DATABASE_URL), artifacts and the bootstrap admin key; a named
# volume mounted there starts out owned by the unprivileged user below.
RUN useradd --create-home --uid 1000 dalab && mkdir /data && chown dalab:dalab /data
COPY --from=build /opt/dalab /opt/dalab
ENV PATH=/opt/dalab/bin:$PATH \
    DA_DATA_DIR=/data \
    HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1 \
    PYTHONUNBUFFERED=1
USER 1000:1000
WORKDIR /home/dalab
EXPOSE 8000
ENTRYPOINT ["dalab"]
# In a container the published port decides who can reach the API, so bind every interface here.
CMD ["serve", "--host", "0.0.0.0", "--port", "8000"]
