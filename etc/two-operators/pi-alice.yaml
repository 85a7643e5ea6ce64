# Two operators, two robots, one room: alice's Pi. Each operator wears nodes and has a Pi with
# their listener (this file and pi-bob.yaml); the base station runs one daemon per robot, each
# following one operator (robot-alice.yaml, robot-bob.yaml). The keys are per wearer, so the
# robots never take each other's operator's postures.
#   uwbposed run --config etc/two-operators/pi-alice.yaml
# Check that each listener reports its own wearer's nodes only (docs/zenoh.md, "Set-ups").

source:
  serial:
    port: /dev/uwb-listener

wearer: alice

robots:
  - name: bus
    type: zenoh
    mode: peer
    listen: [tcp/0.0.0.0:7447]
    require_peer: false
    scouting: false
    key_file: alice.key           # alice's key (uwbposed bus-key alice.key), copied to the base station
