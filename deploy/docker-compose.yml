# skysep as separate containers: a coordinator, one learner per company, two actors, all over
# mutual TLS (docs/security.md).
#   deploy/build-images.sh                      # images, and certificates in deploy/pki/ (kept)
#   docker-compose -f deploy/docker-compose.yml up
# Each container mounts only its own identity's TLS directory, and each company's learner only
# its own data folder (deploy/runs/A, deploy/runs/B): A's container cannot read B's checkpoints.
# Swap company B's learner without touching A:
#   docker-compose -f deploy/docker-compose.yml --profile swap up -d learner-b2
#   (learner-b2 owns B from its registration on; learner-b stops registering, "superseded")
#   docker-compose -f deploy/docker-compose.yml stop learner-b    # when convenient
# Learners share this box with the actors, so they run 1 libtorch thread each
# (docs/service.md#co-tenancy); SKYSEP_LEARNER_THREADS changes it.
# Results land in deploy/runs/coordinator (episodes.jsonl) and deploy/runs/{A,B} (checkpoints).
version: "3.9"

x-learner: &learner
  image: skysep/learner:dev
  depends_on: [coordinator]
  restart: on-failure

services:
  coordinator:
    image: skysep/coordinator:dev
    command: ["--tls-dir", "/tls", "--campaign", "/config/campaign.toml", "--listen", "0.0.0.0:50050",
              "--metrics-listen", "0.0.0.0:9090", "--out", "/data/coordinator",
              "--episodes", "${SKYSEP_EPISODES:-2500}", "--eval-episodes", "${SKYSEP_EVAL_EPISODES:-300}"]
    volumes:
      - ./campaign.toml:/config/campaign.toml:ro
      - ./pki/coordinator:/tls:ro
      - ./runs/coordinator:/data/coordinator
    # Published on this host's loopback only: operators reach it from here, nobody else.
    ports: ["127.0.0.1:50050:50050", "127.0.0.1:9090:9090"]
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
      - ../.libtorch:/libtorch:ro
      - ./pki/learner-a:/tls:ro
      - ./runs/A:/data
    command: ["--tls-dir", "/tls", "--fleet", "A", "--config", "X", "--listen", "0.0.0.0:50051",
              "--advertise", "https://learner-a:50051", "--coordinator", "https://coordinator:50050",
              "--checkpoint", "/data/A.safetensors", "--device", "${SKYSEP_DEVICE:-auto}", "--threads", "${SKYSEP_LEARNER_THREADS:-1}",
              "--metrics-listen", "0.0.0.0:9091"]
    healthcheck:
      test: ["CMD", "/usr/local/bin/skysep-learner", "--tls-dir", "/tls", "--health-check", "https://127.0.0.1:50051"]
      interval: 10s
      timeout: 5s
      retries: 3

  learner-b:
    <<: *learner
    volumes:
      - ../.libtorch:/libtorch:ro
      - ./pki/learner-b:/tls:ro
      - ./runs/B:/data
    command: ["--tls-dir", "/tls", "--fleet", "B", "--config", "Y", "--listen", "0.0.0.0:50052",
              "--advertise", "https://learner-b:50052", "--coordinator", "https://coordinator:50050",
              "--checkpoint", "/data/B.safetensors", "--device", "${SKYSEP_DEVICE:-auto}", "--threads", "${SKYSEP_LEARNER_THREADS:-1}",
              "--metrics-listen", "0.0.0.0:9092"]
    healthcheck:
      test: ["CMD", "/usr/local/bin/skysep-learner", "--tls-dir", "/tls", "--health-check", "https://127.0.0.1:50052"]
      interval: 10s
      timeout: 5s
      retries: 3

  # Company B's replacement learner (another network size), started on demand.
  learner-b2:
    <<: *learner
    profiles: ["swap"]
    volumes:
      - ../.libtorch:/libtorch:ro
      - ./pki/learner-b:/tls:ro
      - ./runs/B:/data
    command: ["--tls-dir", "/tls", "--fleet", "B", "--config", "Y", "--listen", "0.0.0.0:50053",
              "--advertise", "https://learner-b2:50053", "--coordinator", "https://coordinator:50050",
              "--checkpoint", "/data/B2.safetensors", "--hidden", "256", "--device", "${SKYSEP_DEVICE:-auto}", "--threads", "${SKYSEP_LEARNER_THREADS:-1}"]

  actor-1: &actor
    image: skysep/actor:dev
    command: ["--tls-dir", "/tls", "--coordinator", "https://coordinator:50050", "--slots", "1"]
    # Exits 0 when told the campaign is finished; a crash comes back under the same id.
    restart: on-failure
    volumes: ["./pki/actor-node-1:/tls:ro"]
    depends_on: [coordinator]

  actor-2:
    <<: *actor
    volumes: ["./pki/actor-node-2:/tls:ro"]
