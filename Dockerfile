# One image for the three services (see docker-compose.yml).
FROM python:3.11-slim
WORKDIR /app
# A CPU build of torch keeps the image small; point PIP_EXTRA_INDEX_URL at a CPU wheel index if your
# default index serves CUDA builds.
ARG PIP_EXTRA_INDEX_URL=""
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY simulator_server simulator_server
COPY prediction_server prediction_server
COPY agent_client agent_client
COPY models models
RUN pip install --no-cache-dir torch==2.13.0 && pip install --no-cache-dir .
