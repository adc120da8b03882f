# Scrape config for the att services as docker-compose runs them by default (service names resolve on the
# compose network): four processes, the policy served by the embedding process (the shared topology; its Policy
# metrics are on embedding:9102). The `fleet` profile's own policy container: prometheus-fleet.yml. For the local stack (`att stack up`), the run dir gets an equivalent file pointing at
# 127.0.0.1 and the chosen metrics ports: $ATT_CACHE_DIR/stack/prometheus.yml.
global:
  scrape_interval: 5s
  evaluation_interval: 5s
  external_labels:
    project: act-think-abstain

rule_files:
  - rules.yml

scrape_configs:
  - job_name: att-gateway
    static_configs:
      - targets: ["gateway:9101"]
        labels: {service: gateway}
  - job_name: att-embedding
    static_configs:
      - targets: ["embedding:9102"]
        labels: {service: embedding}
  - job_name: att-scoring
    static_configs:
      - targets: ["scoring:9103"]
        labels: {service: scoring}
  - job_name: att-router
    static_configs:
      - targets: ["router:9104"]
        labels: {service: router}
