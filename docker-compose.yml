# A Zenoh router and one container per lunaa service, all from one Dockerfile.
# Every service runs `lunaa service <name>` in client mode against the router; add hosts by
# pointing their --connect at this router (see docs/OPERATIONS.md).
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

  learner:
    <<: *lunaa-service
    command: ["service", "learner", "--connect", "tcp/zenoh:7447"]

  robot_sim:
    <<: *lunaa-service
    command: ["service", "robot_sim", "--connect", "tcp/zenoh:7447", "--sim", "pybullet"]

  cue_fusion:
    <<: *lunaa-service
    command: ["service", "cue_fusion", "--connect", "tcp/zenoh:7447"]
