# The stack: planner replicas (gRPC + /metrics + /ready), HAProxy balancing every gRPC request over them,
# Prometheus scraping each replica (DNS service discovery) and the proxy, Grafana with the dashboard, and an
# optional episode runner.
#   docker compose -f docker/compose.yaml up                       (2 planners, lb, prometheus, grafana)
#   docker compose -f docker/compose.yaml up --scale planner=4     (4 planners; nothing else changes)
#   docker compose -f docker/compose.yaml --profile episodes up episodes
# Callers connect to the proxy on 127.0.0.1:50051. Every port binds to 127.0.0.1 on the host; change the
# left-hand side to expose one. docs/SCALING.md has the measured figures and the Kubernetes equivalent.

services:
  planner:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: runtime
    image: compdiffuser-planner:latest
    environment:
      COMPDIFFUSER_LOG_FORMAT: json
      COMPDIFFUSER_GRACE_SECONDS: "20"
      COMPDIFFUSER_CALLER_METADATA: x-compdiffuser-caller  # set by the proxy (docker/haproxy.cfg)
    # volumes:
    #   - ../models:/app/models:ro        # serve models from the host instead of the baked-in ones
    # No host ports: replicas are reached through the proxy (gRPC) and Prometheus (metrics) on the
    # compose network, so any number of them can run.
    expose:
      - "50051"
      - "9100"
    deploy:
      replicas: 2
    stop_grace_period: 30s               # longer than the server's grace period
    restart: unless-stopped

  lb:
    image: haproxy:2.6-bookworm
    volumes:
      - ./haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    ports:
      - "127.0.0.1:50051:50051"           # gRPC, balanced per request over the ready replicas
      - "127.0.0.1:8404:8404"             # HAProxy's /stats page and /metrics
    depends_on:
      - planner
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.0
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.retention.time=7d"]
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - planner
      - lb

  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus

  episodes:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: episodes                   # the planner image has no MuJoCo; this one adds it
    image: compdiffuser-episodes:latest
    profiles: ["episodes"]
    command: ["--target", "lb:50051", "--model", "pointmaze-medium-stitch", "--episodes-per-task", "2",
              "--seeds", "0", "--no-progress"]
    depends_on:
      planner:
        condition: service_healthy
      lb:
        condition: service_started
