# A Prometheus scrape config for the compose cluster: run Prometheus on the compose network
# (e.g. a `prometheus` service added to docker-compose.yml with this file mounted at
# /etc/prometheus/prometheus.yml). Every service serves the text exposition on port 9100;
# the actors' replicas are found through the compose DNS name `actor` (one A record each).
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: mscv
    static_configs:
      - targets: ["learner:9100", "replay:9100", "model-trainer:9100"]
  - job_name: mscv-policy-servers
    dns_sd_configs:
      - names: ["policy-server"]
        type: A
        port: 9100
  - job_name: mscv-actors
    dns_sd_configs:
      - names: ["actor"]
        type: A
        port: 9100
