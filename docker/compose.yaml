# The stack: planner (gRPC + /metrics), Prometheus scraping it, Grafana with the dashboard, and an optional
# episode runner.   docker compose -f docker/compose.yaml up            (planner, prometheus, grafana)
#                   docker compose -f docker/compose.yaml --profile episodes up episodes
# Every port binds to 127.0.0.1 on the host; change the left-hand side to expose one.

services:
  planner:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: compdiffuser-planner:latest
    environment:
      COMPDIFFUSER_LOG_FORMAT: json
      COMPDIFFUSER_GRACE_SECONDS: "20"
    # volumes:
    #   - ../models:/app/models:ro        # serve models from the host instead of the baked-in ones
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:9100:9100"
    stop_grace_period: 30s               # longer than the server's grace period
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
    image: compdiffuser-planner:latest
    profiles: ["episodes"]
    entrypoint: ["python", "-m", "client.evaluate"]
    command: ["--target", "planner:50051", "--model", "pointmaze-medium-stitch", "--episodes-per-task", "2",
              "--seeds", "0", "--no-progress"]
    depends_on:
      planner:
        condition: service_healthy
