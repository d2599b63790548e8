# Prometheus scrape config of the compose stack (docker/compose.yaml); tests/test_deployment.py runs the real
# Prometheus with it, pointing the planner job at a loopback server instead of Docker's DNS.
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  # Every planner replica, found through Docker's DNS: `planner` resolves to one address per container, so
  # `docker compose up --scale planner=N` is picked up within a refresh, with no change here. Each replica
  # is its own `instance`; the dashboard shows them one by one and summed.
  - job_name: compdiffuser-planner
    metrics_path: /metrics
    dns_sd_configs:
      - names: ["planner"]
        type: A
        port: 9100
        refresh_interval: 10s

  # The load balancer's own view (HAProxy's Prometheus exporter): per-backend-server state and traffic.
  - job_name: haproxy
    metrics_path: /metrics
    static_configs:
      - targets: ["lb:8404"]
