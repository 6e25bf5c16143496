# ADP on Docker Compose: one zenoh router, the four ADP services, Prometheus and Grafana.
#   adp certs init ./credentials                      # once: a CA and one certificate per role
#   ADP_CREDENTIALS=./credentials GRAFANA_ADMIN_PASSWORD=... docker compose up --build
#   docker compose up --scale actor=8 --scale discriminator=3
# Every ADP service is a zenoh *client* of the router over mutual TLS (its role's certificate, mounted as a
# secret; the router's access-control rules allow each role exactly its keys), with an explicit endpoint
# (multicast scouting does not cross container networks), and serves Prometheus metrics on :9100 inside its
# container. The router and every /metrics stay on the internal network; only Grafana publishes a port (on
# loopback by default). Publishing the router: add compose.expose-router.yaml (docs/operations.md).
name: adp

x-adp-service: &adp-service
  image: ${ADP_IMAGE:-adp:latest}
  build: .
  restart: unless-stopped
  environment:
    ADP_CONFIG: /app/deploy/adp.toml
  volumes:
    - ./deploy/adp.toml:/app/deploy/adp.toml:ro
  networks: [internal]
  healthcheck: &adp-health
    test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9100/metrics', timeout=3)"]
    interval: 10s
    timeout: 5s
    retries: 6
    start_period: 60s
  stop_grace_period: 30s

services:
  router:
    image: eclipse/zenoh:1.10.2
    # deploy/zenoh/router.json5 (generated from common/wire/security.py): listens on tls/0.0.0.0:7447 only, requires
    # client certificates signed by the deployment's CA, access control deny-by-default with one policy per
    # role, no multicast scouting; the REST plugin (not covered by access control) listens on 127.0.0.1 inside
    # the container and only serves the healthcheck. No published port: see compose.expose-router.yaml.
    command: ["-c", "/etc/zenoh/router.json5"]
    restart: unless-stopped
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    secrets:
      - {source: adp_ca, target: ca.pem}
      - {source: router_cert, target: router.pem}
      - {source: router_key, target: router.key}
    networks: [internal]
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O /dev/null http://127.0.0.1:8000/@/local/router || exit 1"]
      interval: 5s
      timeout: 3s
      retries: 10

  dataset:
    <<: *adp-service
    secrets:
      - {source: adp_ca, target: ca.pem}
      - {source: dataset_cert, target: dataset.pem}
      - {source: dataset_key, target: dataset.key}
    command: ["serve", "dataset", "--connect", "tls/router:7447", "--metrics-port", "9100", "--data-dir", "/data/datasets"]
    volumes:
      - ./deploy/adp.toml:/app/deploy/adp.toml:ro
      - datasets:/data/datasets
    healthcheck:
      <<: *adp-health
      # The first start builds the reference dataset (IPOPT solves): give it time.
      start_period: 900s
    depends_on:
      router:
        condition: service_healthy

  discriminator-trainer:
    <<: *adp-service
    # Checkpoints into the learner's run dir (the path the learner's checkpoints reference) and resumes D from
    # it after a restart, so both containers must see the same `runs` volume.
    secrets:
      - {source: adp_ca, target: ca.pem}
      - {source: disc_trainer_cert, target: disc_trainer.pem}
      - {source: disc_trainer_key, target: disc_trainer.key}
    command: ["serve", "discriminator", "--role", "trainer", "--connect", "tls/router:7447", "--metrics-port", "9100",
              "--checkpoint-dir", "/data/runs/compose/disc"]
    volumes:
      - ./deploy/adp.toml:/app/deploy/adp.toml:ro
      - runs:/data/runs
    depends_on:
      router:
        condition: service_healthy
      dataset:
        condition: service_healthy

  discriminator:
    # Reward replicas: scale with `--scale discriminator=N`; each holds its own liveliness token.
    # A crashed replica comes back with back-off, at most 5 times (as `adp up`'s stack.* restart settings); a
    # clean exit (0) stays down.
    <<: *adp-service
    restart: on-failure
    secrets:
      - {source: adp_ca, target: ca.pem}
      - {source: reward_cert, target: reward.pem}
      - {source: reward_key, target: reward.key}
    command: ["serve", "discriminator", "--role", "reward", "--connect", "tls/router:7447", "--metrics-port", "9100"]
    deploy:
      replicas: ${DISC_REPLICAS:-2}
      restart_policy: &bounded-restarts
        condition: on-failure
        delay: 1s
        max_attempts: 5
        window: 60s
    depends_on:
      router:
        condition: service_healthy
      discriminator-trainer:
        condition: service_healthy

  learner:
    <<: *adp-service
    # --resume: `docker compose up -d learner` continues from the newest checkpoint in the run dir (a fresh start
    # when there is none). Not restarted: as under `adp up`, a dead learner ends the run (its reason is in its
    # log; a deterministic crash would only crash-loop), and an exit 0 means run.total_steps are spent.
    secrets:
      - {source: adp_ca, target: ca.pem}
      - {source: learner_cert, target: learner.pem}
      - {source: learner_key, target: learner.key}
    command: ["serve", "learner", "--connect", "tls/router:7447", "--metrics-port", "9100", "--run-dir", "/data/runs/compose",
              "--resume"]
    restart: "no"
    volumes:
      - ./deploy/adp.toml:/app/deploy/adp.toml:ro
      - runs:/data/runs
    depends_on:
      router:
        condition: service_healthy
      dataset:
        condition: service_healthy

  actor:
    # Rollout actors: scale with `--scale actor=N`. Restarted after a crash like the reward replicas.
    <<: *adp-service
    restart: on-failure
    secrets:
      - {source: adp_ca, target: ca.pem}
      - {source: actor_cert, target: actor.pem}
      - {source: actor_key, target: actor.key}
    command: ["serve", "actor", "--connect", "tls/router:7447", "--metrics-port", "9100"]
    deploy:
      replicas: ${ACTOR_REPLICAS:-2}
      restart_policy: *bounded-restarts
    depends_on:
      router:
        condition: service_healthy
      learner:
        condition: service_healthy
      discriminator:
        condition: service_healthy

  prometheus:
    image: prom/prometheus:v3.5.0
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.retention.time=7d"]
    volumes:
      - ./deploy/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus:/prometheus
    networks: [internal]  # no published port: it has no authentication; Grafana is the way in
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O /dev/null http://127.0.0.1:9090/-/ready || exit 1"]
      interval: 10s
      timeout: 3s
      retries: 6
    depends_on:
      router:
        condition: service_healthy

  grafana:
    image: grafana/grafana:12.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "false"
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD (Grafana admin password)}
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
    # internal: reaches Prometheus; edge: the published port (an internal network cannot publish one).
    networks: [internal, edge]
    ports:
      - {target: 3000, published: "3000", host_ip: "${GRAFANA_BIND:-127.0.0.1}"}
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O /dev/null http://127.0.0.1:3000/api/health || exit 1"]
      interval: 10s
      timeout: 3s
      retries: 6
    depends_on:
      prometheus:
        condition: service_healthy

volumes:
  datasets:
  runs:
  prometheus:

networks:
  internal:
    internal: true  # no route off the host and no published ports: router, services, /metrics
  edge: {}

# Made once by `adp certs init DIR` (docs/operations.md); each service mounts ca.pem and its own role's pair.
secrets:
  adp_ca:
    file: ${ADP_CREDENTIALS:?run `adp certs init DIR` once and set ADP_CREDENTIALS=DIR}/ca.pem
  router_cert:
    file: ${ADP_CREDENTIALS:?run `adp certs init DIR` once and set ADP_CREDENTIALS=DIR}/router.pem
  router_key:
    file: ${ADP_CREDENTIALS:?run `adp certs init DIR` once and set ADP_CREDENTIALS=DIR}/router.key
  dataset_cert:
    file: ${ADP_CREDENTIALS:?run `adp certs init DIR` once and set ADP_CREDENTIALS=DIR}/dataset.pem
  dataset_key:
    file: ${ADP_CREDENTIALS:?run `adp certs init DIR` once and set ADP_CREDENTIALS=DIR}/dataset.key
  disc_trainer_cert:
    file: ${ADP_CREDENTIALS:?run `adp certs init DIR` once and set ADP_CREDENTIALS=DIR}/disc_trainer.pem
  disc_trainer_key:
    file: ${ADP_CREDENTIALS:?run `adp certs init DIR` once and set ADP_CREDENTIALS=DIR}/disc_trainer.key
  reward_cert:
    file: ${ADP_CREDENTIALS:?run `adp certs init DIR` once and set ADP_CREDENTIALS=DIR}/reward.pem
  reward_key:
    file: ${ADP_CREDENTIALS:?run `adp certs init DIR` once and set ADP_CREDENTIALS=DIR}/reward.key
  learner_cert:
    file: ${ADP_CREDENTIALS:?run `adp certs init DIR` once and set ADP_CREDENTIALS=DIR}/learner.pem
  learner_key:
    file: ${ADP_CREDENTIALS:?run `adp certs init DIR` once and set ADP_CREDENTIALS=DIR}/learner.key
  actor_cert:
    file: ${ADP_CREDENTIALS:?run `adp certs init DIR` once and set ADP_CREDENTIALS=DIR}/actor.pem
  actor_key:
    file: ${ADP_CREDENTIALS:?run `adp certs init DIR` once and set ADP_CREDENTIALS=DIR}/actor.key
