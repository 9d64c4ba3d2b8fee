# Prometheus for `docker compose --profile monitoring up`: scrapes the API's /metrics (cluster-wide job,
# queue and duration metrics come from the database, so the API alone is enough).
global:
  scrape_interval: 15s
scrape_configs:
  - job_name: dalab
    metrics_path: /metrics
    static_configs:
      - targets: ["api:8000"]
