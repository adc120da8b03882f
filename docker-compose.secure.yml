# The secure override: TLS (mutual, with the development CA of `att certs`) and tokens on all five services and
# every internal hop, for a compose stack a lab network can reach. Use it over the base file:
#
#   att certs --out deploy/secrets/tls --hosts 127.0.0.1,localhost,gateway,embedding,scoring,router,policy,<lab host>
#   printf 'ATT_SERVICE_TOKEN=%s\n' "$(att tokens add --file deploy/secrets/tokens.json --name compose --role service)" \
#     > deploy/secrets/service.env && chmod 600 deploy/secrets/service.env
#   att tokens add --file deploy/secrets/tokens.json --name arm-1 --role robot     # one per robot; printed once
#   ATT_PUBLISH_HOST=0.0.0.0 docker compose -f docker-compose.yml -f docker-compose.secure.yml up -d
#
# What changes (docs/deployment.md, "Securing the stack and compose"):
# - the certificates folder is mounted read-only at /run/att/tls (ATT_TLS_DIR, default deploy/secrets/tls) and
#   every server gets --server-tls-dir: server.pem/server.key to serve, ca.pem to require client certificates,
#   client.pem/client.key and ca.pem for its own outbound hops (gateway -> peers, router -> scoring/embedding);
# - the token file is a secret at /run/secrets/att_tokens (ATT_AUTH_TOKENS, default deploy/secrets/tokens.json),
#   read by --server-auth-tokens on every server; it holds hashes only;
# - the service token the internal hops present comes from an env file (ATT_SERVICE_ENV_FILE, default
#   deploy/secrets/service.env, one line ATT_SERVICE_TOKEN=...), never from a command line;
# - --server-allow-insecure-network is gone from every command, so a server missing either refuses to start;
# - the health checks speak TLS with the client certificate (health needs no token); Prometheus still scrapes the
#   plain-HTTP metrics ports over the compose network, unchanged; metrics, Prometheus and Grafana stay on 127.0.0.1.
# `command` replaces the base file's list, so each one below is the base's without the insecure flag, plus TLS and
# tokens. Validated without an engine by `docker-compose -f docker-compose.yml -f docker-compose.secure.yml config`
# (tests/test_deploy.py).

x-secure: &secure
  env_file: ["${ATT_SERVICE_ENV_FILE:-deploy/secrets/service.env}"]
  volumes:
    - "${ATT_TLS_DIR:-./deploy/secrets/tls}:/run/att/tls:ro"
  secrets: [att_tokens]

services:
  embedding:
    <<: *secure
    command:
      - --server-host=0.0.0.0
      - --server-port=50052
      - --server-metrics-port=9102
      - --server-tls-dir=/run/att/tls
      - --server-auth-tokens=/run/secrets/att_tokens
      - --backbone-device=cuda
      - --serve-policy=${ATT_EMBEDDING_SERVE_POLICY:-true}
      - --batching-max-batch=${ATT_BATCHING_MAX_BATCH:-16}
      - --batching-max-queue-delay-ms=${ATT_BATCHING_MAX_QUEUE_DELAY_MS:-0}
    healthcheck:
      test: ["CMD", "grpc_health_probe", "-addr=127.0.0.1:50052", "-connect-timeout=2s", "-rpc-timeout=2s",
             "-tls", "-tls-ca-cert=/run/att/tls/ca.pem", "-tls-client-cert=/run/att/tls/client.pem",
             "-tls-client-key=/run/att/tls/client.key", "-tls-server-name=embedding"]

  policy:
    <<: *secure
    command:
      - --server-host=0.0.0.0
      - --server-port=50055
      - --server-metrics-port=9105
      - --server-tls-dir=/run/att/tls
      - --server-auth-tokens=/run/secrets/att_tokens
      - --backend=lerobot
      - --backbone-device=cuda
      - --batching-max-batch=${ATT_BATCHING_MAX_BATCH:-16}
      - --batching-max-queue-delay-ms=${ATT_BATCHING_MAX_QUEUE_DELAY_MS:-0}
    healthcheck:
      test: ["CMD", "grpc_health_probe", "-addr=127.0.0.1:50055", "-connect-timeout=2s", "-rpc-timeout=2s",
             "-tls", "-tls-ca-cert=/run/att/tls/ca.pem", "-tls-client-cert=/run/att/tls/client.pem",
             "-tls-client-key=/run/att/tls/client.key", "-tls-server-name=policy"]

  scoring:
    <<: *secure
    command:
      - --server-host=0.0.0.0
      - --server-port=50053
      - --server-metrics-port=9103
      - --server-tls-dir=/run/att/tls
      - --server-auth-tokens=/run/secrets/att_tokens
    healthcheck:
      test: ["CMD", "grpc_health_probe", "-addr=127.0.0.1:50053", "-connect-timeout=2s", "-rpc-timeout=2s",
             "-tls", "-tls-ca-cert=/run/att/tls/ca.pem", "-tls-client-cert=/run/att/tls/client.pem",
             "-tls-client-key=/run/att/tls/client.key", "-tls-server-name=scoring"]

  router:
    <<: *secure
    command:
      - --server-host=0.0.0.0
      - --server-port=50054
      - --server-metrics-port=9104
      - --server-tls-dir=/run/att/tls
      - --server-auth-tokens=/run/secrets/att_tokens
      - --scoring-target=scoring:50053
      - --score-in-process=${ATT_ROUTER_SCORE_IN_PROCESS:-false}
      - --embedding-target=embedding:50052
    healthcheck:
      test: ["CMD", "grpc_health_probe", "-addr=127.0.0.1:50054", "-connect-timeout=2s", "-rpc-timeout=2s",
             "-tls", "-tls-ca-cert=/run/att/tls/ca.pem", "-tls-client-cert=/run/att/tls/client.pem",
             "-tls-client-key=/run/att/tls/client.key", "-tls-server-name=router"]

  gateway:
    <<: *secure
    command:
      - --server-host=0.0.0.0
      - --server-port=50051
      - --server-metrics-port=9101
      - --server-tls-dir=/run/att/tls
      - --server-auth-tokens=/run/secrets/att_tokens
      - --embedding-target=embedding:50052
      - --scoring-target=scoring:50053
      - --router-target=router:50054
      - --policy-target=${ATT_POLICY_TARGET:-embedding:50052}
      - --episode-store=/var/cache/att/episodes
      - --route-in-process=${ATT_GATEWAY_ROUTE_IN_PROCESS:-false}
      - --speculative-first-chunk=${ATT_GATEWAY_SPECULATIVE_FIRST_CHUNK:-false}
      - --monitor-bundle=${ATT_MONITOR_BUNDLE:-}
      - --on-alarm=${ATT_ON_ALARM:-stop}
    healthcheck:
      test: ["CMD", "grpc_health_probe", "-addr=127.0.0.1:50051", "-connect-timeout=2s", "-rpc-timeout=2s",
             "-tls", "-tls-ca-cert=/run/att/tls/ca.pem", "-tls-client-cert=/run/att/tls/client.pem",
             "-tls-client-key=/run/att/tls/client.key", "-tls-server-name=gateway"]

secrets:
  att_tokens:
    file: "${ATT_AUTH_TOKENS:-./deploy/secrets/tokens.json}"
