# Prometheus for the occdiff compose deployment (profile `monitoring`).
# Every server replica answers on the network alias `predictor`; DNS service discovery finds them all,
# including replicas added later with `docker compose up --scale`.
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  - job_name: occdiff-server
    metrics_path: /metrics
    dns_sd_configs:
      - names: [predictor]
        type: A
        port: 8000
        refresh_interval: 15s
