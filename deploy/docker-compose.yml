# skysep as separate containers: a coordinator, one learner per company, two actors.
#   deploy/build-images.sh                      # images from this checkout (no registry)
#   docker-compose -f deploy/docker-compose.yml up
# Swap company B's learner without touching A:
#   docker-compose -f deploy/docker-compose.yml --profile swap up -d learner-b2
#   (learner-b2 owns B from its registration on; learner-b stops registering, "superseded")
#   docker-compose -f deploy/docker-compose.yml stop learner-b    # when convenient
# Results land in deploy/runs/ (episodes.jsonl, checkpoints).
version: "3.9"

x-learner: &learner
  image: skysep/learner:dev
  volumes:
    - ../.libtorch:/libtorch:ro
    - ./runs:/data
  depends_on: [coordinator]

services:
  coordinator:
    image: skysep/coordinator:dev
    command: ["--campaign", "/config/campaign.toml", "--listen", "0.0.0.0:50050",
              "--metrics-listen", "0.0.0.0:9090", "--out", "/data/coordinator",
              "--episodes", "${SKYSEP_EPISODES:-2500}", "--eval-episodes", "${SKYSEP_EVAL_EPISODES:-300}"]
    volumes:
      - ./campaign.toml:/config/campaign.toml:ro
      - ./runs:/data
    ports: ["50050:50050", "9090:9090"]

  learner-a:
    <<: *learner
    command: ["--fleet", "A", "--config", "X", "--listen", "0.0.0.0:50051",
              "--advertise", "http://learner-a:50051", "--coordinator", "http://coordinator:50050",
              "--checkpoint", "/data/A.safetensors", "--device", "${SKYSEP_DEVICE:-auto}",
              "--metrics-listen", "0.0.0.0:9091"]

  learner-b:
    <<: *learner
    command: ["--fleet", "B", "--config", "Y", "--listen", "0.0.0.0:50052",
              "--advertise", "http://learner-b:50052", "--coordinator", "http://coordinator:50050",
              "--checkpoint", "/data/B.safetensors", "--device", "${SKYSEP_DEVICE:-auto}",
              "--metrics-listen", "0.0.0.0:9092"]

  # Company B's replacement learner (another network size), started on demand.
  learner-b2:
    <<: *learner
    profiles: ["swap"]
    command: ["--fleet", "B", "--config", "Y", "--listen", "0.0.0.0:50053",
              "--advertise", "http://learner-b2:50053", "--coordinator", "http://coordinator:50050",
              "--checkpoint", "/data/B2.safetensors", "--hidden", "256", "--device", "${SKYSEP_DEVICE:-auto}"]

  actor-1: &actor
    image: skysep/actor:dev
    command: ["--coordinator", "http://coordinator:50050", "--slots", "1", "--id", "actor-1"]
    depends_on: [coordinator]

  actor-2:
    <<: *actor
    command: ["--coordinator", "http://coordinator:50050", "--slots", "1", "--id", "actor-2"]
