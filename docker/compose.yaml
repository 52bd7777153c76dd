# vipose on a Zenoh router: router + tracking service + a synthetic recording replayed
# into it (objects initialised from ground truth). From the repository root:
#   docker compose -f docker/compose.yaml up --build
#
# NOT BUILT OR RUN: written on machines without a Docker engine (see docker/README.md).
#
# Every vipose container is a Zenoh *client* of the router: `--mode client` keeps
# retrying until the router answers (no start-order race), and `--connect` turns
# multicast scouting off (multicast rarely works across container networks).

name: vipose

x-vipose: &vipose
  image: vipose:cpu
  build:
    context: ..
    dockerfile: docker/Dockerfile

services:
  router:
    # Keep the router on the same Zenoh release as the Python package (eclipse-zenoh
    # 1.10.x here); 1.x releases interoperate, 0.x does not.
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    ports:
      - "7447:7447"   # rigs, clients and vipose-view on the host: --connect tcp/localhost:7447

  service:
    <<: *vipose
    restart: unless-stopped
    depends_on: [router]
    command: ["--mode", "client", "--connect", "tcp/router:7447", "--instance", "docker"]
    volumes:
      - state:/var/lib/vipose

  # One-shot: a 10 s synthetic recording of the five built-in objects into /data.
  synth:
    <<: *vipose
    entrypoint: ["vipose-synth"]
    command: ["--out", "/data/scene.mcap", "--seconds", "10", "--seed", "0", "--quiet"]
    volumes:
      - recordings:/data

  # Replays it into the router once the recording is written; --init-from-gt sends
  # each object's ground-truth pose and mesh to the service before its first frame.
  replay:
    <<: *vipose
    entrypoint: ["vipose-replay"]
    command: ["/data/scene.mcap", "--init-from-gt", "--init-timeout", "30",
              "--wait-subscribers", "30", "--quiet",
              "--mode", "client", "--connect", "tcp/router:7447"]
    depends_on:
      router:
        condition: service_started
      service:
        condition: service_started
      synth:
        condition: service_completed_successfully
    volumes:
      - recordings:/data:ro

  # A pose client (uncomment, or run it on the host with --connect tcp/localhost:7447):
  # pose:
  #   <<: *vipose
  #   entrypoint: ["vipose-pose"]
  #   command: ["watch", "rig0", "--mode", "client", "--connect", "tcp/router:7447"]
  #   depends_on: [service]

volumes:
  state:
  recordings:
