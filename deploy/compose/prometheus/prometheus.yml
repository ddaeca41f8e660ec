# Prometheus scrape config for the compose stack (the CI integration check scrapes a local server
# with this same file, only the target and interval changed).
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: lanet
    metrics_path: /metrics
    static_configs:
      - targets: ["lanet:9090"]
