# InTAP deployment: a zenohd router and one container per service (ARCHITECTURE.md section 2).
# `docker compose up` -> router on :7447, tablet page on :8080, Rerun web viewer on :9090.
# Not runnable on the development machines (no Docker engine); tests/test_deploy.py checks what it can.
x-intap: &intap
  build: .
  image: intap:latest
  restart: unless-stopped
  environment:
    ZENOH_CONFIG: /opt/intap/deploy/zenoh/session.json5
    INTAP_NAMESPACE: intap/cell0
  depends_on:
    zenohd:
      condition: service_healthy

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O- http://localhost:8000/@/local/router || exit 1"]
      interval: 5s
      timeout: 3s
      retries: 10

  sim:
    <<: *intap
    command: ["sim"]

  segmenter:
    <<: *intap
    command: ["segmenter"]

  graph-store:
    <<: *intap
    command: ["graph-store", "--db", "/data/graph.db"]
    volumes:
      - graph-data:/data

  executor:
    <<: *intap
    command: ["executor"]

  viewer:
    <<: *intap
    command: ["viewer", "--viewer", "web", "--bind", "0.0.0.0", "--web-port", "9090", "--grpc-port", "9876"]
    ports:
      - "9090:9090"
      - "9876:9876"

  gui:
    <<: *intap
    command: ["gui", "--host", "0.0.0.0", "--port", "8080"]
    environment:
      ZENOH_CONFIG: /opt/intap/deploy/zenoh/session.json5
      INTAP_NAMESPACE: intap/cell0
      INTAP_GUI_TOKEN: ${INTAP_GUI_TOKEN:?set INTAP_GUI_TOKEN, the operator token of the tablet page}
    ports:
      - "8080:8080"

volumes:
  graph-data:
