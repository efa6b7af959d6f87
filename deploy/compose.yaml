# SPARC Stream on one Docker host: a router, the server, the edge and the sim,
# each a Zenoh client of the router (key expressions sparc/<robot>/**).
#
#   docker compose -f deploy/compose.yaml up --build
#   docker compose -f deploy/compose.yaml logs -f sim        # episode results
#
# Across machines run the router where both sides reach it and point --connect at
# it (README, "Operating across two machines"). Raw frames go through the router
# by copy here; on a robot, run the robot process and the edge on one host as
# peers to pass them through shared memory.
x-sparc: &sparc
  build: {context: .., dockerfile: deploy/Dockerfile}
  image: sparc-stream:latest
  init: true
  stop_signal: SIGTERM
  stop_grace_period: 20s
  restart: on-failure

services:
  router:
    <<: *sparc
    command: [router, --zenoh-config, deploy/zenoh/router.json5]
    ports: ["7447:7447"]

  server:
    <<: *sparc
    command: [server, --zenoh-config, deploy/zenoh/client.json5, --connect, tcp/router:7447,
              --codec, hyperprior]
    depends_on: [router]
    # On a GPU host: add `--device cuda` above and reserve the GPU:
    # deploy:
    #   resources:
    #     reservations:
    #       devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]

  edge:
    <<: *sparc
    command: [edge, --zenoh-config, deploy/zenoh/client.json5, --connect, tcp/router:7447,
              --codec, hyperprior]
    depends_on: [router]

  sim:
    <<: *sparc
    command: [sim, --zenoh-config, deploy/zenoh/client.json5, --connect, tcp/router:7447,
              --task, lift, --seeds, "42", "43", "44", --results-json, /runs/sim.json]
    depends_on: [router, server, edge]
    restart: "no"
    volumes: ["../runs:/runs"]
