# The hardened two-machine set-up, the base station's side (the Pi's: pi.yaml here): it follows
# w1 over mutual TLS and takes only what is sealed with w1's key.
#   uwbposed check-config --config etc/hardened/base-station.yaml

source:
  zenoh:
    wearer: w1
    take: posture
    mode: client
    connect: [tls/uwb-pi.lan:7447]   # the name in the Pi's certificate
    scouting: false
    key_file: w1.key              # the Pi's copy of the wearer's key, owner-only
    zenoh_config: base-zenoh.json5
    max_skew_s: 1.0               # keep both machines on NTP
    lost_after_s: 1.0
    lease_s: 2

robots:
  - name: tello
    type: tello
    host: 192.168.10.1
    stall_s: 0.5
    stall_action: land
    stall_action_after_s: 10

ui:
  listen: 127.0.0.1:8080
