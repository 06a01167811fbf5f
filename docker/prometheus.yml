# Scrapes the API's /metrics: its requests per route, and the job metrics the workers add
# to Redis after every step (jobs by state, step durations, scans, queue depth), so one
# target covers every worker (see service/metrics.py).
global:
  scrape_interval: 15s
scrape_configs:
  - job_name: slam-api
    metrics_path: /metrics
    static_configs:
      - targets: ["api:8000"]
