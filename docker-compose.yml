# The att services, Prometheus and Grafana. Same ports as `make up` (gateway 50051, embedding 50052,
# scoring 50053, router 50054, policy 50055; metrics 9101-9105), Prometheus 9090, Grafana 3000.
#
#   docker compose up -d          # or docker-compose (1.29+) up -d: one GPU, the shared topology
#
# One backbone per GPU by default: the embedding container also serves att.v1.Policy on its model (one vision pass
# per observation; --serve-policy) and the gateway's policy target is the embedding service, so four containers
# run and one NVIDIA GPU is reserved (NVIDIA Container Toolkit). For a fleet, the `fleet` profile adds a policy
# container on a second GPU of its own:
#   ATT_EMBEDDING_SERVE_POLICY=false ATT_POLICY_TARGET=policy:50055 ATT_PROMETHEUS_CONFIG=prometheus-fleet.yml \
#     docker compose --profile fleet up -d
# Embedding and policy batch concurrent requests into one forward pass (ATT_BATCHING_MAX_BATCH rows, waiting at
# most ATT_BATCHING_MAX_QUEUE_DELAY_MS for batch-mates; a max batch of 1 turns it off). With no ATT_CHECKPOINT /
# ATT_BUNDLE set, the one-shot `bootstrap` service builds the offline tiny SmolVLA and the bootstrap bundle
# (labelled by source, not by outcome: see tools/bootstrap.py) into the shared att-cache volume;
# set both to paths inside that volume (or a mounted one) to serve a real checkpoint and calibration.
# Validated without an engine by `docker-compose -f docker-compose.yml config` (tests/test_deploy.py).
# A switch chosen by a variable is written --x=${ATT_...:-true}: compose substitutes a value, it cannot pick
# between --x and --no-x (the services read --x=true / --x=false as those two).
#
# Plaintext, no tokens: each server binds 0.0.0.0 inside its container so its peers reach it over the private
# compose network, which the servers refuse without TLS and tokens unless --server-allow-insecure-network is
# given; it is given here because nothing outside this host reaches them: every port is published on 127.0.0.1
# only (ATT_PUBLISH_HOST). To serve robots on a lab network, add the secure override, which turns on TLS and tokens
# on all five services and every internal hop and drops that flag:
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up -d   (docker-compose.secure.yml says how)
# and only then publish the gRPC ports beyond this host (ATT_PUBLISH_HOST=0.0.0.0). Metrics, Prometheus and
# Grafana stay on 127.0.0.1 either way.

x-att-service: &att-service
  restart: unless-stopped
  environment: &att-env
    HF_HUB_OFFLINE: "1"
    ATT_CACHE_DIR: /var/cache/att
    ATT_CHECKPOINT: ${ATT_CHECKPOINT:-}
    ATT_BUNDLE: ${ATT_BUNDLE:-}
  volumes:
    - att-cache:/var/cache/att
  stop_grace_period: 15s

x-gpu: &gpu
  resources:
    reservations:
      devices:
        - driver: nvidia
          count: 1
          capabilities: [gpu]

services:
  bootstrap:
    <<: *att-service
    image: att-embedding:latest
    build:
      context: .
      dockerfile: deploy/docker/embedding.Dockerfile
    restart: "no"
    entrypoint: ["python", "-m", "tools.bootstrap", "--unless-configured"]
    command: []
    healthcheck:
      disable: true

  embedding:
    <<: *att-service
    image: att-embedding:latest
    build:
      context: .
      dockerfile: deploy/docker/embedding.Dockerfile
    command:
      - --server-host=0.0.0.0
      - --server-port=50052
      - --server-metrics-port=9102
      - --server-allow-insecure-network
      - --backbone-device=cuda
      # true: Policy on this model too (the shared topology); false with the fleet profile's policy container
      - --serve-policy=${ATT_EMBEDDING_SERVE_POLICY:-true}
      - --batching-max-batch=${ATT_BATCHING_MAX_BATCH:-16}
      - --batching-max-queue-delay-ms=${ATT_BATCHING_MAX_QUEUE_DELAY_MS:-0}
    ports: ["${ATT_PUBLISH_HOST:-127.0.0.1}:50052:50052", "127.0.0.1:9102:9102"]
    deploy: *gpu
    depends_on:
      bootstrap:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "grpc_health_probe", "-addr=127.0.0.1:50052", "-connect-timeout=2s", "-rpc-timeout=2s"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 300s

  policy:
    <<: *att-service
    profiles: [fleet]  # a policy process of its own, on a second GPU (see the top of this file)
    image: att-policy:latest
    build:
      context: .
      dockerfile: deploy/docker/policy.Dockerfile
    command:
      - --server-host=0.0.0.0
      - --server-port=50055
      - --server-metrics-port=9105
      - --server-allow-insecure-network
      - --backend=lerobot
      - --backbone-device=cuda
      - --batching-max-batch=${ATT_BATCHING_MAX_BATCH:-16}
      - --batching-max-queue-delay-ms=${ATT_BATCHING_MAX_QUEUE_DELAY_MS:-0}
    ports: ["${ATT_PUBLISH_HOST:-127.0.0.1}:50055:50055", "127.0.0.1:9105:9105"]
    deploy: *gpu
    depends_on:
      bootstrap:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "grpc_health_probe", "-addr=127.0.0.1:50055", "-connect-timeout=2s", "-rpc-timeout=2s"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 300s

  scoring:
    <<: *att-service
    image: att-scoring:latest
    build:
      context: .
      dockerfile: deploy/docker/scoring.Dockerfile
    command:
      - --server-host=0.0.0.0
      - --server-port=50053
      - --server-metrics-port=9103
      - --server-allow-insecure-network
    ports: ["${ATT_PUBLISH_HOST:-127.0.0.1}:50053:50053", "127.0.0.1:9103:9103"]
    depends_on:
      bootstrap:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "grpc_health_probe", "-addr=127.0.0.1:50053", "-connect-timeout=2s", "-rpc-timeout=2s"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 60s

  router:
    <<: *att-service
    image: att-router:latest
    build:
      context: .
      dockerfile: deploy/docker/router.Dockerfile
    command:
      - --server-host=0.0.0.0
      - --server-port=50054
      - --server-metrics-port=9104
      - --server-allow-insecure-network
      - --scoring-target=scoring:50053
      # true: the router scores with its own copy of the bundle, one hop fewer per StartEpisode (docs/deployment.md)
      - --score-in-process=${ATT_ROUTER_SCORE_IN_PROCESS:-false}
      - --embedding-target=embedding:50052
    ports: ["${ATT_PUBLISH_HOST:-127.0.0.1}:50054:50054", "127.0.0.1:9104:9104"]
    depends_on:
      bootstrap:
        condition: service_completed_successfully
      scoring:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "grpc_health_probe", "-addr=127.0.0.1:50054", "-connect-timeout=2s", "-rpc-timeout=2s"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 60s

  gateway:
    <<: *att-service
    image: att-gateway:latest
    build:
      context: .
      dockerfile: deploy/docker/gateway.Dockerfile
    command:
      - --server-host=0.0.0.0
      - --server-port=50051
      - --server-metrics-port=9101
      - --server-allow-insecure-network
      - --embedding-target=embedding:50052
      - --scoring-target=scoring:50053
      - --router-target=router:50054
      # the shared topology's Policy is the embedding service; policy:50055 with the fleet profile
      - --policy-target=${ATT_POLICY_TARGET:-embedding:50052}
      - --episode-store=/var/cache/att/episodes
      # true: the gateway routes with its own copy of the bundle (ATT_BUNDLE or the bootstrap), without the
      # router and scoring hops; ReloadBundle then goes to the gateway's port (docs/deployment.md)
      - --route-in-process=${ATT_GATEWAY_ROUTE_IN_PROCESS:-false}
      # true: the first PredictChunk runs alongside Embed and Route (docs/deployment.md)
      - --speculative-first-chunk=${ATT_GATEWAY_SPECULATIVE_FIRST_CHUNK:-false}
      # the run-time monitor: a bundle from `att calibrate --monitor` (a path in the att-cache volume); empty: none.
      # ATT_ON_ALARM: what an alarm does, stop (end the episode with Abstain), think or log (README)
      - --monitor-bundle=${ATT_MONITOR_BUNDLE:-}
      - --on-alarm=${ATT_ON_ALARM:-stop}
    ports: ["${ATT_PUBLISH_HOST:-127.0.0.1}:50051:50051", "127.0.0.1:9101:9101"]
    depends_on:
      embedding:
        condition: service_healthy
      scoring:
        condition: service_healthy
      router:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "grpc_health_probe", "-addr=127.0.0.1:50051", "-connect-timeout=2s", "-rpc-timeout=2s"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 120s

  prometheus:
    image: prom/prometheus:v2.53.0
    restart: unless-stopped
    command:
      # prometheus-fleet.yml also scrapes the fleet profile's policy container
      - --config.file=/etc/prometheus/${ATT_PROMETHEUS_CONFIG:-prometheus.yml}
      - --storage.tsdb.path=/prometheus
      - --web.enable-lifecycle
    volumes:
      - ./deploy/prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports: ["127.0.0.1:9090:9090"]
    depends_on: [gateway, embedding, scoring, router]

  grafana:
    image: grafana/grafana:11.1.0
    restart: unless-stopped
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/att/dashboard.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboard.json:/var/lib/grafana/dashboards/att/dashboard.json:ro
      - grafana-data:/var/lib/grafana
    ports: ["127.0.0.1:3000:3000"]
    depends_on: [prometheus]

volumes:
  att-cache:
  prometheus-data:
  grafana-data:
