# Two operators, two robots, one room: bob's Pi (see pi-alice.yaml for the whole set-up).
#   uwbposed run --config etc/two-operators/pi-bob.yaml

source:
  serial:
    port: /dev/uwb-listener

wearer: bob

robots:
  - name: bus
    type: zenoh
    mode: peer
    listen: [tcp/0.0.0.0:7447]
    require_peer: false
    scouting: false
    key_file: bob.key             # bob's key (uwbposed bus-key bob.key), copied to the base station
