# The secured variant of docker-compose.yml (docs/SECURITY.md): Zenoh over TLS with one
# credential per service and a deny-by-default access list, the study server over HTTPS.
#   lunaa secure init "$PWD/lab-secure" --hosts <this host's name>,zenoh   # zenoh: the router's
#   export LUNAA_SECURE_DIR="$PWD/lab-secure"                           # name inside compose
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up --build
# The directory is mounted read-only at the same absolute path (the configs name their
# certificate files by absolute path), so LUNAA_SECURE_DIR must be absolute. Dashboard:
# https://<this host>:8000/ (browsers must trust DIR/ca.pem). Port 7447 now speaks TLS only.
x-secure-dir: &secure-dir
  - ${LUNAA_SECURE_DIR:?set LUNAA_SECURE_DIR to the absolute lunaa secure init directory}:${LUNAA_SECURE_DIR}:ro

services:
  zenoh:
    command: ["-c", "${LUNAA_SECURE_DIR}/router.json5"]
    volumes: *secure-dir

  study_server:
    command: ["serve", "--host", "0.0.0.0", "--port", "8000", "--db", "/data/lunaa.db",
              "--mode", "client", "--connect", "tls/zenoh:7447",
              "--secure", "${LUNAA_SECURE_DIR}"]
    volumes:
      - lunaa-data:/data
      - ${LUNAA_SECURE_DIR}:${LUNAA_SECURE_DIR}:ro
    healthcheck:
      test: ["CMD", "python", "-c",
             "import ssl, urllib.request; urllib.request.urlopen('https://localhost:8000/healthz', context=ssl.create_default_context(cafile='${LUNAA_SECURE_DIR}/ca.pem'))"]

  learner:
    command: ["service", "learner", "--connect", "tls/zenoh:7447",
              "--secure", "${LUNAA_SECURE_DIR}"]
    volumes: *secure-dir

  robot_sim:
    command: ["service", "robot_sim", "--connect", "tls/zenoh:7447", "--sim", "pybullet",
              "--secure", "${LUNAA_SECURE_DIR}"]
    volumes: *secure-dir

  cue_fusion:
    command: ["service", "cue_fusion", "--connect", "tls/zenoh:7447",
              "--secure", "${LUNAA_SECURE_DIR}"]
    volumes: *secure-dir
