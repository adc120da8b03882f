# Scrape config for the five att processes of docker-compose's `fleet` profile (ATT_PROMETHEUS_CONFIG=
# prometheus-fleet.yml): prometheus.yml's jobs and the policy container's (tests/test_deploy.py keeps them in step).
# For the local stack (`att stack up`), the run dir gets an equivalent file pointing at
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
  - job_name: att-policy
    static_configs:
      - targets: ["policy:9105"]
        labels: {service: policy}
