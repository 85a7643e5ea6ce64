# uwbposed on a Raspberry Pi next to the wearer: it reads the listener and classifies the
# postures, and puts the wearer on Zenoh for a base station that drives the robots
# (etc/base-station.yaml). Two machines, one Wi-Fi; no robot is driven from here.
#   uwbposed check-config --config etc/pi-listener.yaml
#   uwbposed run --config etc/pi-listener.yaml
# It publishes (docs/zenoh.md, "The wearer on Zenoh"):
#   uwbposed/w1/posture   the posture JSON, at each change and at rate_hz
#   uwbposed/w1/ranges    every frame's ten distances (70 bytes at 15 Hz)
#   uwbposed/w1/alive/..  a liveliness token: the base station's robots go safe when it goes
# each sealed under the wearer's key (w1.key); a hardened set-up with TLS and access control as
# well is in etc/hardened/.

source:
  serial:
    port: /dev/uwb-listener       # udev symlink of the TIERS listener node (115200 7O2 by default)

wearer: w1                        # names the keys above: one chunk, no '/', no spaces

robots:
  - name: bus
    type: zenoh
    mode: peer                    # a peer that listens: the base station connects to it, and so
    listen: [tcp/0.0.0.0:7447]    # may several daemons there (one per robot)
    require_peer: false           # publish with nobody there yet (no reconnects while alone)
    scouting: false               # only explicit endpoints
    key_file: w1.key              # the wearer's key (next to this file): every message sealed with it.
                                  # Make it once, `uwbposed bus-key w1.key`, and copy it to the base station
    rate_hz: 10                   # heartbeat: the base station's robots are safe stall_s after the last one
    ranges: true                  # the base station may classify them with its own model (take: ranges)
    # tls:                        # for tls/ endpoints (zenoh's transport/link/tls settings)
    #   listen_certificate: /etc/uwbposed/pi.pem
    #   listen_private_key: /etc/uwbposed/pi.key

# ui:                             # the live view (the base station has one too)
#   listen: 127.0.0.1:8080
