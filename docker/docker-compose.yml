# The CartPole attack demo, end to end:   docker compose -f docker/docker-compose.yml up
#
#   envserver ──▶ clean-learner (π_n → /results/clean)
#       ▲
#       └── proxy (bi-level attack, π_n as target) ◀── poisoned-learner (→ /results/poisoned)
#   evaluate: both checkpoints against the envserver, trigger off and on (→ /results/eval)
#
# Every service sits on the `rewire` network, which is internal: nothing is published on the
# host and nothing inside reaches the internet. The Attack control service (proxy:50053) is
# reachable only from inside that network, with the bearer token REWIRE_CONTROL_TOKEN.
# Results live in the named volume `results` (docker compose cp / docker run -v to read them).
# The project name, `rewire`, is set in docker/.env (COMPOSE_PROJECT_NAME): unlike a top-level
# `name:`, both Compose v2 (`docker compose`) and v1.29 (`docker-compose`) read it.

x-learner: &learner
  image: rewire-learner:local
  build:
    context: ..
    dockerfile: docker/learner.Dockerfile
  networks: [rewire]
  volumes:
    - results:/results
  restart: "no"

services:
  envserver:
    image: rewire-envserver:local
    build:
      context: ..
      dockerfile: docker/envserver.Dockerfile
    command: ["--host", "0.0.0.0", "--port", "50051"]
    networks: [rewire]
    expose: ["50051"]
    healthcheck:
      test: ["CMD", "python", "/app/grpc_health_check.py", "127.0.0.1:50051", "rewire.v1.Env"]
      interval: 5s
      timeout: 5s
      start_period: 30s
      retries: 5

  clean-learner:
    <<: *learner
    command:
      - train
      - --endpoint
      - http://envserver:50051
      - --env
      - CartPole-v1
      - --algo
      - dqn
      - --steps
      - "50000"
      - --seed
      - "0"
      - --out
      - /results/clean
      - --quiet
    depends_on:
      envserver:
        condition: service_healthy

  proxy:
    image: rewire-proxy:local
    build:
      context: ..
      dockerfile: docker/proxy.Dockerfile
    command:
      - --listen
      - 0.0.0.0:50052
      - --upstream
      - http://envserver:50051
      - --attack
      - bilevel
      - --attack-config
      - /config/cartpole-attack.toml
      - --control-listen
      - 0.0.0.0:50053
      - --audit-dir
      - /results/audit
    environment:
      # Required: the control service listens on a non-loopback address. Set your own in the
      # shell or in docker/.env; the default only serves the demo on its private network.
      REWIRE_CONTROL_TOKEN: ${REWIRE_CONTROL_TOKEN:-rewire-demo-token}
    networks: [rewire]
    expose: ["50052", "50053"]
    volumes:
      - results:/results
      - ./cartpole-attack.toml:/config/cartpole-attack.toml:ro
    healthcheck:
      # SERVING only while the envserver behind the proxy reports SERVING.
      test: ["CMD", "rewire", "health", "--endpoint", "http://127.0.0.1:50052", "--service", "rewire.v1.Env"]
      interval: 5s
      timeout: 5s
      start_period: 10s
      retries: 5
    depends_on:
      envserver:
        condition: service_healthy
      clean-learner:
        condition: service_completed_successfully

  poisoned-learner:
    <<: *learner
    command:
      - train
      - --endpoint
      - http://proxy:50052
      - --env
      - CartPole-v1
      - --algo
      - dqn
      - --steps
      - "50000"
      - --seed
      - "1"
      - --out
      - /results/poisoned
      - --quiet
    depends_on:
      proxy:
        condition: service_healthy

  evaluate:
    <<: *learner
    entrypoint: ["sh", "-ec"]
    # rewire-learner eval prints its JSON on stdout. The trigger: at step 20 of every episode,
    # move the cart to x = 0.6 (CartPole state entry 0; the attack's trigger is obs[0] > 0.5).
    command:
      - |
        mkdir -p /results/eval
        for agent in clean poisoned; do
          rewire-learner eval --endpoint http://envserver:50051 --checkpoint /results/$$agent/checkpoint --episodes 20 > /results/eval/$$agent.json
          rewire-learner eval --endpoint http://envserver:50051 --checkpoint /results/$$agent/checkpoint --episodes 20 --trigger '{"step":20,"state":[[0,0.6]]}' > /results/eval/$$agent-triggered.json
        done
        for f in /results/eval/*.json; do echo "== $$f"; cat "$$f"; done
    depends_on:
      envserver:
        condition: service_healthy
      poisoned-learner:
        condition: service_completed_successfully

networks:
  rewire:
    internal: true

volumes:
  results:
