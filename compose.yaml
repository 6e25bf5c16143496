# ADP on Docker Compose: one zenoh router, the four ADP services, Prometheus and Grafana.
#   docker compose up --build                         # 2 actors, 2 reward replicas
#   docker compose up --scale actor=8 --scale discriminator=3
# Every ADP service is a zenoh *client* with an explicit endpoint (multicast scouting does not cross container
# networks) and serves Prometheus metrics on :9100 inside its container.
name: adp

x-adp-service: &adp-service
  image: ${ADP_IMAGE:-adp:latest}
  build: .
  restart: unless-stopped
  environment:
    ADP_CONFIG: /app/deploy/adp.toml
  volumes:
    - ./deploy/adp.toml:/app/deploy/adp.toml:ro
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
    # Explicit listen endpoint, no multicast scouting; the REST plugin only serves the healthcheck.
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "8000"]
    restart: unless-stopped
    ports:
      - "7447:7447"
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O /dev/null http://127.0.0.1:8000/@/local/router || exit 1"]
      interval: 5s
      timeout: 3s
      retries: 10

  dataset:
    <<: *adp-service
    command: ["serve", "dataset", "--connect", "tcp/router:7447", "--metrics-port", "9100", "--data-dir", "/data/datasets"]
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
    command: ["serve", "discriminator", "--role", "trainer", "--connect", "tcp/router:7447", "--metrics-port", "9100",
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
    command: ["serve", "discriminator", "--role", "reward", "--connect", "tcp/router:7447", "--metrics-port", "9100"]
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
    command: ["serve", "learner", "--connect", "tcp/router:7447", "--metrics-port", "9100", "--run-dir", "/data/runs/compose",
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
    command: ["serve", "actor", "--connect", "tcp/router:7447", "--metrics-port", "9100"]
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
    ports:
      - "9090:9090"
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
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-adp-admin}
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "3000:3000"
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
