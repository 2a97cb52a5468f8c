# skysep as separate containers: a coordinator, one learner per company, scalable actors, all
# over mutual TLS (docs/deploy.md, docs/security.md).
#   deploy/build-images.sh                      # images, and certificates in deploy/pki/ (kept)
#   docker-compose -f deploy/docker-compose.yml up [--scale actor=4]
#   docker-compose -f deploy/docker-compose.yml -f deploy/docker-compose.gpu.yml up   # GPUs
# Each container mounts only its own identity's TLS directory, and each company's learner only
# its own checkpoint volume: A's container cannot read B's checkpoints.
# Swap company B's learner without touching A:
#   docker-compose -f deploy/docker-compose.yml --profile swap up -d learner-b2
#   (learner-b2 owns B from its registration on; learner-b stops registering, "superseded")
#   docker-compose -f deploy/docker-compose.yml stop learner-b    # when convenient
# Ports are published on this host's loopback only (empty SKYSEP_*_PORT: a free port).
# Results: the journal in volume `journal`, checkpoints in `checkpoints-a`/`checkpoints-b`:
#   docker cp "$(docker-compose -f deploy/docker-compose.yml ps -q coordinator)":/data/episodes.jsonl .
version: "3.9"

x-learner: &learner
  image: skysep/learner:dev
  depends_on: [coordinator]
  # A crash restarts it from its newest checkpoint.
  restart: on-failure
  environment:
    SKYSEP_DEVICE: ${SKYSEP_DEVICE:-auto}
  # Learners share this box with the actors: each gets a CPU quota, and its libtorch threads
  # follow the quota (docs/deploy.md#co-tenancy).
  deploy:
    resources:
      limits:
        cpus: "${SKYSEP_LEARNER_CPUS:-1}"

services:
  coordinator:
    image: skysep/coordinator:dev
    command: ["--tls-dir", "/tls", "--campaign", "/config/campaign.toml", "--listen", "0.0.0.0:50050",
              "--metrics-listen", "0.0.0.0:9090", "--out", "/data",
              "--episodes", "${SKYSEP_EPISODES:-2500}", "--eval-episodes", "${SKYSEP_EVAL_EPISODES:-300}"]
    volumes:
      - ./campaign.toml:/config/campaign.toml:ro
      - ./pki/coordinator:/tls:ro
      - journal:/data
    ports: ["127.0.0.1:${SKYSEP_COORDINATOR_PORT-50050}:50050", "127.0.0.1:${SKYSEP_METRICS_PORT-9090}:9090"]
    # It exits 0 when the campaign is done; a crash restarts it on its journal.
    restart: on-failure
    # The image has no shell: the binary checks its own gRPC health.
    healthcheck:
      test: ["CMD", "/usr/local/bin/skysep-coordinator", "--tls-dir", "/tls", "--health-check", "https://127.0.0.1:50050"]
      interval: 10s
      timeout: 5s
      retries: 3

  learner-a:
    <<: *learner
    volumes:
      - ./pki/learner-a:/tls:ro
      - checkpoints-a:/data
    command: ["--tls-dir", "/tls", "--fleet", "A", "--config", "X", "--listen", "0.0.0.0:50051",
              "--advertise", "https://learner-a:50051", "--coordinator", "https://coordinator:50050",
              "--checkpoint", "/data/A.safetensors", "--metrics-listen", "0.0.0.0:9091"]
    # For company A's operators on this host (skysep status --learner A=https://127.0.0.1:PORT).
    ports: ["127.0.0.1:${SKYSEP_LEARNER_A_PORT-50051}:50051"]
    healthcheck:
      test: ["CMD", "/usr/local/bin/skysep-learner", "--tls-dir", "/tls", "--health-check", "https://127.0.0.1:50051"]
      interval: 10s
      timeout: 5s
      retries: 3

  learner-b:
    <<: *learner
    volumes:
      - ./pki/learner-b:/tls:ro
      - checkpoints-b:/data
    command: ["--tls-dir", "/tls", "--fleet", "B", "--config", "Y", "--listen", "0.0.0.0:50052",
              "--advertise", "https://learner-b:50052", "--coordinator", "https://coordinator:50050",
              "--checkpoint", "/data/B.safetensors", "--metrics-listen", "0.0.0.0:9092"]
    ports: ["127.0.0.1:${SKYSEP_LEARNER_B_PORT-50052}:50052"]
    healthcheck:
      test: ["CMD", "/usr/local/bin/skysep-learner", "--tls-dir", "/tls", "--health-check", "https://127.0.0.1:50052"]
      interval: 10s
      timeout: 5s
      retries: 3

  # Company B's replacement learner (another network size), started on demand; it keeps its
  # checkpoint beside the first one's on B's volume.
  learner-b2:
    <<: *learner
    profiles: ["swap"]
    volumes:
      - ./pki/learner-b:/tls:ro
      - checkpoints-b:/data
    command: ["--tls-dir", "/tls", "--fleet", "B", "--config", "Y", "--listen", "0.0.0.0:50053",
              "--advertise", "https://learner-b2:50053", "--coordinator", "https://coordinator:50050",
              "--checkpoint", "/data/B2.safetensors", "--hidden", "256"]
    ports: ["127.0.0.1:${SKYSEP_LEARNER_B2_PORT-50053}:50053"]
    healthcheck:
      test: ["CMD", "/usr/local/bin/skysep-learner", "--tls-dir", "/tls", "--health-check", "https://127.0.0.1:50053"]
      interval: 10s
      timeout: 5s
      retries: 3

  # Rollout workers: `--scale actor=N`. All hold the pool certificate `actor/pool`; each opens
  # its session as pool/<container hostname>, which a restart of that container keeps.
  actor:
    image: skysep/actor:dev
    command: ["--tls-dir", "/tls", "--coordinator", "https://coordinator:50050", "--instance", "hostname",
              "--slots", "${SKYSEP_ACTOR_SLOTS:-1}"]
    scale: 2
    # Exits 0 when told the campaign is finished; a crash comes back under the same session.
    restart: on-failure
    volumes: ["./pki/actor-pool:/tls:ro"]
    depends_on: [coordinator]

volumes:
  journal: {}
  checkpoints-a: {}
  checkpoints-b: {}
