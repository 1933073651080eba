# A Zenoh router, the study server and one station's services, all `lunaa` from one Dockerfile.
# Every service runs `lunaa service <name>` in client mode against the router; add hosts by
# pointing their --connect at this router (see docs/OPERATIONS.md).
#   cp lunaa.env.example lunaa.env   # then set LUNAA_EXPERIMENTER_TOKEN in it
#   docker compose up --build        # dashboard on http://<this host>:8000/
x-lunaa-service: &lunaa-service
  build: .
  image: lunaa-study:latest
  restart: unless-stopped
  depends_on: [zenoh]
  environment:
    LUNAA__ZENOH__MODE: client
    LUNAA__ZENOH__MULTICAST_SCOUTING: "false"

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    ports:
      - "7447:7447"
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]

  # The study server (dashboard, tablet pages, REST, the recorder): its database lives in the
  # named volume, its experimenter token comes from the env file.
  study_server:
    <<: *lunaa-service
    command: ["serve", "--host", "0.0.0.0", "--port", "8000", "--db", "/data/lunaa.db",
              "--mode", "client", "--connect", "tcp/zenoh:7447"]
    env_file: [lunaa.env]
    ports:
      - "8000:8000"
    volumes:
      - lunaa-data:/data
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 10s
      timeout: 3s
      retries: 3

  learner:
    <<: *lunaa-service
    command: ["service", "learner", "--connect", "tcp/zenoh:7447"]

  # One station (booth): its robot and its face feed. cue_fusion reads OpenFace rows from
  # --openface-csv when given (mount the CSV's directory), else only the response-time cue.
  robot_sim:
    <<: *lunaa-service
    command: ["service", "robot_sim", "--connect", "tcp/zenoh:7447", "--sim", "pybullet"]

  cue_fusion:
    <<: *lunaa-service
    command: ["service", "cue_fusion", "--connect", "tcp/zenoh:7447"]

volumes:
  lunaa-data: {}
