# uwbposed on the base station: no listener here; it takes the postures of the wearer on the Pi
# (etc/pi-listener.yaml) over Zenoh and drives the robots, with the same fail-safe, override
# (`uwbposed ctl`) and live view as a daemon with the listener plugged in.
#   uwbposed check-config --config etc/base-station.yaml
#   uwbposed run --config etc/base-station.yaml
# The wearer's daemon dying or dropping off the Wi-Fi (its liveliness token goes) puts every
# robot in its safe state at once; a wearer that just goes quiet, stall_s after its last message.

source:
  zenoh:
    wearer: w1                    # whom to follow: the Pi's top-level wearer
    take: posture                 # their postures; or `ranges`, classified by this daemon's model
    mode: client                  # a client of the Pi's listening peer
    connect: [tcp/192.168.1.30:7447]   # the Pi's address
    scouting: false
    key_file: w1.key              # the wearer's key, the Pi's copy: nothing else is taken (docs/zenoh.md)
    connect_timeout_s: 2.0        # one connect attempt
    reconnect_min_s: 0.5          # a lost Pi is retried with backoff between these
    reconnect_max_s: 10.0
    max_ahead_s: 5.0              # a posture time this far ahead of our clock is refused (keep both on NTP)
    max_skew_s: 1.0               # a sealed message sent further ahead, or longer ago, is refused
    lost_after_s: 1.0             # no sealed message for this long: the wearer is lost, robots safe
    # lease_s: 3                  # how soon the Pi drops us when we vanish; we drop a silent Pi after ITS lease

# model: ../models/default.onnx   # used with take: ranges only (omitted: the bundled default model)

robots:
  - name: tello
    type: tello
    host: 192.168.10.1            # the drone (this host on its Wi-Fi; the Pi on the lab's)
    rate_hz: 10
    stall_s: 0.5                  # no fresh posture from the Pi for this long: hover ...
    stall_action: land            # ... and land once after stall_action_after_s of it
    stall_action_after_s: 10

  - name: tb4
    type: turtlebot4
    connect: [tcp/192.168.1.20:7447]   # the robot's zenoh-bridge-ros2dds: a session of its own
    namespace: robot1
    message: Twist
    stall_s: 0.5

ui:
  listen: 127.0.0.1:8080          # shows "following w1's posture" and the wearers seen on the bus
