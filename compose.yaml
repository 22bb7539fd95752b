# InTAP deployment on one machine: a zenohd router and one container per service (ARCHITECTURE.md section 2).
# `scripts/make-certs.sh --passwords` first (writes ./secrets), then `docker compose up` -> router on
# 127.0.0.1:7447, tablet page on :8080 (set INTAP_GUI_TOKEN), Rerun web viewer on 127.0.0.1:9090.
# Security (docs/security.md): every service logs in as itself (INTAP_USER) with only its own password (a compose
# secret); the router's access control (deploy/zenoh/router.json5) decides what each may do. Links stay on this
# host (the compose network, loopback ports); for several hosts use router-tls.json5 as docs/security.md says.
# Not runnable on the development machines (no Docker engine); tests/unit/test_deploy.py checks what it can.
x-env: &env
  ZENOH_CONFIG: /opt/intap/deploy/zenoh/session.json5
  INTAP_NAMESPACE: intap/cell0
  INTAP_SECRETS: /run/secrets

x-intap: &intap
  build: .
  image: intap:latest
  restart: unless-stopped
  depends_on:
    zenohd:
      condition: service_healthy

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    # router.json5 listens on loopback only; in its container it must listen on the compose network. The REST
    # plugin (health check) is bound to the container's own loopback: it would bypass the access control.
    command: ["-c", "/etc/zenoh/router.json5", "--listen", "tcp/0.0.0.0:7447", "--rest-http-port", "127.0.0.1:8000"]
    working_dir: /run  # router.json5 reads secrets/users.txt
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    secrets:
      - source: users
        target: users.txt
    ports:
      - "127.0.0.1:7447:7447"
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O- http://127.0.0.1:8000/@/local/router || exit 1"]
      interval: 5s
      timeout: 3s
      retries: 10

  sim:
    <<: *intap
    command: ["sim"]
    environment: {<<: *env, INTAP_USER: sim}
    secrets: [{source: sim, target: sim.password}]

  segmenter:
    <<: *intap
    command: ["segmenter"]
    environment: {<<: *env, INTAP_USER: segmenter}
    secrets: [{source: segmenter, target: segmenter.password}]

  graph-store:
    <<: *intap
    command: ["graph-store", "--db", "/data/graph.db"]
    environment: {<<: *env, INTAP_USER: graph-store}
    secrets: [{source: graph-store, target: graph-store.password}]
    volumes:
      - graph-data:/data

  tool-estimator:
    <<: *intap
    command: ["tool-estimator"]
    environment: {<<: *env, INTAP_USER: tool-estimator}
    secrets: [{source: tool-estimator, target: tool-estimator.password}]

  # a ROS 2 robot (rmw_zenoh) instead of the simulator: `docker compose --profile ros up` (docs/ros2.md); the
  # router's rules allow its robot the name `robot`, which the executor then watches (`--robot robot`)
  ros-bridge:
    <<: *intap
    profiles: ["ros"]
    command: ["ros-bridge", "--robot", "robot"]
    environment: {<<: *env, INTAP_USER: ros-bridge}
    secrets: [{source: ros-bridge, target: ros-bridge.password}]

  executor:
    <<: *intap
    command: ["executor"]
    environment: {<<: *env, INTAP_USER: executor}
    secrets: [{source: executor, target: executor.password}]

  viewer:
    <<: *intap
    command: ["viewer", "--viewer", "web", "--bind", "0.0.0.0", "--web-port", "9090", "--grpc-port", "9876"]
    environment: {<<: *env, INTAP_USER: viewer}
    secrets: [{source: viewer, target: viewer.password}]
    ports:  # the Rerun viewer has no login: this host only
      - "127.0.0.1:9090:9090"
      - "127.0.0.1:9876:9876"

  gui:
    <<: *intap
    command: ["gui", "--host", "0.0.0.0", "--port", "8080"]
    environment:
      <<: *env
      INTAP_USER: gui
      INTAP_GUI_TOKEN: ${INTAP_GUI_TOKEN:?set INTAP_GUI_TOKEN, the operator token of the tablet page}
    secrets: [{source: gui, target: gui.password}]
    ports:  # the tablet reaches it over the network; plain HTTP (docs/security.md)
      - "8080:8080"

secrets:
  users: {file: ./secrets/users.txt}
  sim: {file: ./secrets/sim.password}
  segmenter: {file: ./secrets/segmenter.password}
  graph-store: {file: ./secrets/graph-store.password}
  executor: {file: ./secrets/executor.password}
  viewer: {file: ./secrets/viewer.password}
  gui: {file: ./secrets/gui.password}
  tool-estimator: {file: ./secrets/tool-estimator.password}
  ros-bridge: {file: ./secrets/ros-bridge.password}

volumes:
  graph-data:
