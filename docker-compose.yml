# The three services of ActiveNav. `docker compose up --scale agent=4` runs four evaluating agents
# against one simulator service (two worker processes) and one prediction server (dynamic batching).
# `TASK=follow_line docker compose up` evaluates another task's shipped model (models/TASK.safetensors).
#
# TLS and an access token are off by default on one host. To turn them on (docs/deployment.md), set in the
# shell or in .env: ACTIVENAV_ACCESS_TOKEN; and ACTIVENAV_TLS_CERT, ACTIVENAV_TLS_KEY, ACTIVENAV_TLS_CA (paths
# inside the containers, e.g. under ./certs, mounted at /certs: a certificate for the names simulator,
# predictor and 127.0.0.1, which the health checks use).
x-security: &security
  ACTIVENAV_ACCESS_TOKEN: "${ACTIVENAV_ACCESS_TOKEN:-}"
  ACTIVENAV_TLS_CERT: "${ACTIVENAV_TLS_CERT:-}"
  ACTIVENAV_TLS_KEY: "${ACTIVENAV_TLS_KEY:-}"
  ACTIVENAV_TLS_CA: "${ACTIVENAV_TLS_CA:-}"

services:
  simulator:
    build: .
    command: ["simulator-server", "serve", "--host", "0.0.0.0", "--port", "5555", "--workers", "2"]
    environment: *security
    volumes: ["./certs:/certs:ro"]
    healthcheck:
      test: ["CMD", "python", "-m", "protocol.health", "127.0.0.1:5555", "--expect", "simulator"]
      interval: 5s
      timeout: 5s
      retries: 12

  predictor:
    build: .
    # load_model (hot swaps) only with a token: ACTIVENAV_CONTROL_TOKEN=... docker compose up; without one the
    # predictor serves its model and refuses swaps (it is bound beyond loopback)
    command: ["prediction-server", "serve", "--model", "models/${TASK:-reach_flag}.safetensors", "--host", "0.0.0.0",
              "--port", "6000", "--max-batch", "64", "--max-wait-ms", "2", "--model-control"]
    environment:
      <<: *security
      ACTIVENAV_CONTROL_TOKEN: "${ACTIVENAV_CONTROL_TOKEN:-}"
    volumes: ["./certs:/certs:ro"]
    healthcheck:
      test: ["CMD", "python", "-m", "protocol.health", "127.0.0.1:6000", "--expect", "predictor"]
      interval: 5s
      timeout: 5s
      retries: 12

  agent:
    build: .
    command: ["agent-client", "evaluate", "--task", "${TASK:-reach_flag}", "--rounds", "100", "--agents", "2",
              "--sim", "simulator:5555", "--predictor", "predictor:6000", "--out", "/tmp/eval.jsonl"]
    environment:
      <<: *security
      ACTIVENAV_CONTROL_TOKEN: "${ACTIVENAV_CONTROL_TOKEN:-}"
    volumes: ["./certs:/certs:ro"]
    depends_on:
      simulator:
        condition: service_healthy
      predictor:
        condition: service_healthy
