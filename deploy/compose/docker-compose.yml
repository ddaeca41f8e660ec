# lanet + Prometheus + Grafana on one machine. From this folder:  docker compose up --build
#   gRPC      localhost:50051   (lanet predict --addr http://localhost:50051 …)
#   metrics   localhost:9090/metrics
#   Prometheus localhost:9091   Grafana localhost:3000 (dashboard "lanet", anonymous viewer)
# Every port is published on the host's loopback only. With TLS and bearer tokens (files mounted as
# compose secrets): docker compose -f docker-compose.yml -f docker-compose.secure.yml up --build
name: lanet

services:
  lanet:
    build:
      context: ../..
      dockerfile: Dockerfile
    image: lanet:latest
    environment:
      LANET_MAX_BATCH_SCENES: "4"
      LANET_QUEUE_CAPACITY: "256"
      LANET_DRAIN_TIMEOUT: "30s"
      LANET_WORKERS: "4"
      LANET_THREADS: "1"
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:9090:9090"
    # The drain (LANET_DRAIN_TIMEOUT) plus a margin, so that SIGKILL never cuts it short.
    stop_grace_period: 40s
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.1
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      # 9090 on the host is lanet's /metrics.
      - "127.0.0.1:9091:9090"
    depends_on:
      - lanet
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.1.3
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/lanet.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped
