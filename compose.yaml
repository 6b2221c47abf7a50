# ASMQ as one container per process, meeting at a Zenoh router (`asmq router`: a Python
# session in router mode; the official eclipse/zenoh image would do as well).
#
#   docker compose up --build          # trains the small preset as run `compose-demo`
#   docker compose run --rm --no-deps recorder verify /app/recordings/compose-demo.mcap
#
# The router admits only the run's three roles (user/password, deploy/zenoh/credentials.txt)
# and its access-control list (`asmq.services.security.run_acl`) lets each publish only its
# own topics; see docs/security.md. The passwords there are demo values: replace them (and
# add TLS, same file) before the router is reachable from other hosts.
#
# The recording (and the trainer's checkpoints) land in the `recordings` volume. A run id
# is used once: before another `up`, remove the volume (`docker compose down -v`) or change
# `--run` in all three commands. tests/test_compose.py runs these very commands on loopback.
name: asmq

x-asmq: &asmq
  build:
    context: .
    dockerfile: Dockerfile
  image: asmq:latest

services:
  router:
    <<: *asmq
    command: ["router", "--listen", "tcp/0.0.0.0:7447",
              "--zenoh-config", "deploy/zenoh/router.json5"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1)"]
      interval: 1s
      timeout: 2s
      retries: 30

  trainer:
    <<: *asmq
    command: ["trainer", "--mode", "client", "--connect", "tcp/router:7447",
              "--zenoh-config", "deploy/zenoh/trainer.json5",
              "--run", "compose-demo", "--preset", "small",
              "--out", "/app/recordings", "--checkpoint-dir", "/app/recordings/checkpoints"]
    volumes:
      - recordings:/app/recordings
    depends_on:
      router:
        condition: service_healthy

  evaluator:
    <<: *asmq
    command: ["evaluator", "--mode", "client", "--connect", "tcp/router:7447",
              "--zenoh-config", "deploy/zenoh/evaluator.json5", "--run", "compose-demo"]
    depends_on:
      router:
        condition: service_healthy

  recorder:
    <<: *asmq
    command: ["recorder", "--mode", "client", "--connect", "tcp/router:7447",
              "--zenoh-config", "deploy/zenoh/recorder.json5",
              "--run", "compose-demo", "--out", "/app/recordings"]
    volumes:
      - recordings:/app/recordings
    depends_on:
      router:
        condition: service_healthy

volumes:
  recordings:
