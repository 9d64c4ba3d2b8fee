# Drive Anywhere Lab on one Docker host: the API, scalable job workers and PostgreSQL with a volume.
# Optional profiles:
#   ray         a Ray head that runs the dalab Ray driver, plus scalable Ray worker nodes
#   llm         an OpenAI-compatible LLM server (Ollama) for concept proposals, wired through DA_LLM_*
#   monitoring  Prometheus scraping the API's /metrics
#
#   docker compose up -d --build                      # api + 1 worker + postgres
#   docker compose up -d --scale worker=4             # more workers (each runs DA_WORKERS_PER_CONTAINER)
#   docker compose --profile ray up -d                # + Ray (set RAY_AUTH_TOKEN in .env first)
#   docker compose --profile llm up -d                # + Ollama; set DA_LLM_BASE_URL=http://llm:11434/v1
#   docker compose exec api cat /data/admin.key       # the bootstrap admin API key
#
# Settings come from the environment (DA_*, see service/settings.py) and from a .env file beside this one.
name: dalab

x-dalab-image: &dalab-image
  image: dalab:${DALAB_TAG:-latest}
  build:
    context: .
    args:
      # CPU wheels by default; https://download.pytorch.org/whl/cu128 builds the CUDA variant.
      TORCH_INDEX_URL: ${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}

x-dalab-env: &dalab-env
  DA_DATABASE_URL: postgresql+psycopg://dalab:${POSTGRES_PASSWORD:-dalab}@postgres:5432/dalab
  DA_DATA_DIR: /data
  DA_LOG_FORMAT: json
  DA_LEASE_S: ${DA_LEASE_S:-60}
  DA_MAX_ATTEMPTS: ${DA_MAX_ATTEMPTS:-3}
  # Empty = the offline rule-based stub. With the llm profile: http://llm:11434/v1 and an Ollama model.
  DA_LLM_BASE_URL: ${DA_LLM_BASE_URL:-}
  DA_LLM_MODEL: ${DA_LLM_MODEL:-qwen2.5:7b-instruct}
  DA_LLM_API_KEY: ${DA_LLM_API_KEY:-}

x-ray-env: &ray-env
  RAY_AUTH_MODE: token
  RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:-}

services:
  postgres:
    image: postgres:16-alpine
    environment:
      POSTGRES_USER: dalab
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-dalab}
      POSTGRES_DB: dalab
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U dalab -d dalab"]
      interval: 5s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  api:
    <<: *dalab-image
    # The API only queues; the worker (and ray-head) services run the jobs.
    command: ["serve", "--host", "0.0.0.0", "--port", "8000", "--executor", "none"]
    environment:
      <<: *dalab-env
    ports:
      - "127.0.0.1:${DA_PORT:-8000}:8000"  # loopback of the host; put a TLS proxy in front to share it
    volumes:
      - data:/data
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v1/health', timeout=4)"]
      interval: 10s
      timeout: 5s
      start_period: 60s
      retries: 5
    restart: unless-stopped

  worker:
    <<: *dalab-image
    command: ["worker"]
    environment:
      <<: *dalab-env
      DA_WORKERS: ${DA_WORKERS_PER_CONTAINER:-1}
    volumes:
      - data:/data  # artifacts (plots, trained policies) must be where the API serves them from
    depends_on:
      api:
        condition: service_healthy  # the API migrates the schema first
    stop_grace_period: 60s  # a stopped worker finishes its trial; an unfinished job's lease expires
    restart: unless-stopped

  ray-head:
    <<: *dalab-image
    profiles: ["ray"]
    # The head node also runs the dalab Ray driver: it claims jobs and runs them on actors cluster-wide.
    entrypoint: ["sh", "-c"]
    command:
      - ray start --head --port=6379 --num-cpus=${RAY_HEAD_CPUS:-2} --dashboard-host=0.0.0.0 --disable-usage-stats
        && exec dalab worker --executor ray
    environment:
      <<: [*dalab-env, *ray-env]
      DA_RAY_ADDRESS: auto
      DA_RAY_JOB_CPUS: ${DA_RAY_JOB_CPUS:-1}
      DA_RAY_JOB_GPUS: ${DA_RAY_JOB_GPUS:-0}
    shm_size: 2gb  # Ray's object store lives in /dev/shm
    ports:
      - "127.0.0.1:8265:8265"  # Ray dashboard
    volumes:
      - data:/data
    depends_on:
      api:
        condition: service_healthy
    restart: unless-stopped

  ray-worker:
    <<: *dalab-image
    profiles: ["ray"]
    entrypoint: ["ray"]
    command: ["start", "--address=ray-head:6379", "--block", "--disable-usage-stats"]
    environment:
      <<: [*dalab-env, *ray-env]
    shm_size: 2gb
    volumes:
      - data:/data
    depends_on:
      - ray-head
    restart: unless-stopped

  llm:
    image: ollama/ollama:latest
    profiles: ["llm"]
    # OpenAI-compatible API at http://llm:11434/v1; fetch a model once:
    #   docker compose exec llm ollama pull qwen2.5:7b-instruct
    volumes:
      - ollama:/root/.ollama
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:latest
    profiles: ["monitoring"]
    volumes:
      - ./docker/prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - api

volumes:
  pgdata:
  data:
  ollama:
