# The secured variant of docker-compose.yml (docs/SECURITY.md): Zenoh over TLS with one
# credential per service and a deny-by-default access list, the study server over HTTPS.
#   lunaa secure init lab-secure --hosts <this host's name>,zenoh   # zenoh: the router's name
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up --build   # in compose
# LUNAA_SECURE_DIR (default ./lab-secure) is mounted read-only at /secure in every container;
# the configs name their files relative to themselves, and zenohd runs in /secure. Dashboard:
# https://<this host>:8000/ (browsers must trust lab-secure/ca.pem). Port 7447 speaks TLS only.
x-secure-dir: &secure-dir
  - ${LUNAA_SECURE_DIR:-./lab-secure}:/secure:ro

services:
  zenoh:
    working_dir: /secure
    command: ["-c", "/secure/router.json5"]
    volumes: *secure-dir

  study_server:
    command: ["serve", "--host", "0.0.0.0", "--port", "8000", "--db", "/data/lunaa.db",
              "--mode", "client", "--connect", "tls/zenoh:7447", "--secure", "/secure"]
    volumes:
      - lunaa-data:/data
      - ${LUNAA_SECURE_DIR:-./lab-secure}:/secure:ro
    healthcheck:
      test: ["CMD", "python", "-c",
             "import ssl, urllib.request; urllib.request.urlopen('https://localhost:8000/healthz', context=ssl.create_default_context(cafile='/secure/ca.pem'))"]

  learner:
    command: ["service", "learner", "--connect", "tls/zenoh:7447", "--secure", "/secure"]
    volumes: *secure-dir

  robot_sim:
    command: ["service", "robot_sim", "--connect", "tls/zenoh:7447", "--sim", "pybullet",
              "--secure", "/secure"]
    volumes: *secure-dir

  cue_fusion:
    command: ["service", "cue_fusion", "--connect", "tls/zenoh:7447", "--secure", "/secure"]
    volumes: *secure-dir
