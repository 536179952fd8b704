# One image for the three services (see docker-compose.yml).
FROM python:3.11-slim
WORKDIR /app
# A CPU build of torch keeps the image small; point PIP_EXTRA_INDEX_URL at a CPU wheel index if your
# default index serves CUDA builds.
ARG PIP_EXTRA_INDEX_URL=""
# extras to install, e.g. --build-arg EXTRAS=ray,onnx for a Ray cluster's image (docs/deployment.md)
ARG EXTRAS=""
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY simulator_server simulator_server
COPY prediction_server prediction_server
COPY agent_client agent_client
COPY activenav_research activenav_research
COPY models models
COPY recipes recipes
RUN pip install --no-cache-dir torch==2.13.0 && pip install --no-cache-dir ".${EXTRAS:+[$EXTRAS]}"
