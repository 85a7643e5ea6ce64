# The hardened two-machine set-up, the Pi's side (the base station's: base-station.yaml here).
# Two locks, each enough to keep a rogue's postures off the robots, both on:
# - the wearer's key (key_file): every posture, ranges and token sealed with it; the base station
#   takes nothing that is not (docs/zenoh.md, "The wearer's key");
# - zenoh's own transport security (zenoh_config: pi-zenoh.json5): mutual TLS, so only a holder of
#   a certificate of your CA connects at all, and access control, so the base station may read
#   the wearer's keys and nothing else, and nobody may put anything here.
# Make the key once and copy it, owner-only, to the base station:
#   uwbposed bus-key /etc/uwbposed/w1.key && scp -p /etc/uwbposed/w1.key base:/etc/uwbposed/
# The certificates: docs/zenoh.md, "A hardened set-up" (one CA, a certificate per machine).
#   uwbposed check-config --config etc/hardened/pi.yaml

source:
  serial:
    port: /dev/uwb-listener

wearer: w1

robots:
  - name: bus
    type: zenoh
    mode: peer
    listen: [tls/0.0.0.0:7447]    # TLS only (the json5 allows no other protocol)
    require_peer: false
    scouting: false
    key_file: w1.key              # /etc/uwbposed/w1.key next to /etc/uwbposed/config.yaml
    zenoh_config: pi-zenoh.json5  # certificates, mTLS, access control
    lease_s: 2                    # the base station finds a Pi gone without a TCP close within 2 s
