# Prometheus scrape config for the planning server (used by docker/compose.yaml and the integration test).
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: compdiffuser-planner
    metrics_path: /metrics
    static_configs:
      - targets: ["planner:9100"]
