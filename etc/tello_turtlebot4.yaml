# uwbposed: the paper's second experiment, a Tello and a TurtleBot 4 driven by the same postures.
# The ground robot drives a square (forward, turn left/right, backward); the drone follows the
# same moves and also changes height (up/down) and takes off and lands.
#   uwbposed check-config --config etc/tello_turtlebot4.yaml
#   uwbposed run --config etc/tello_turtlebot4.yaml
# The host needs both links: the Tello's Wi-Fi (the drone is 192.168.10.1) and a route to the
# TurtleBot 4 (a second interface, e.g. Ethernet or a USB Wi-Fi adapter).
# Each robot has its own task: a slow or lost robot never delays the other or the classifier.

source:
  serial:
    port: /dev/uwb-listener       # udev symlink of the TIERS listener node (115200 7O2 by default)
    gate: {port: /dev/uwb-node1}  # node 1, fed 's' before every ranging cycle (docs/tof-gate.md)

wearer: w1

robots:
  - name: tello
    type: tello
    host: 192.168.10.1            # the drone
    rate_hz: 10                   # rc setpoints per second (also the keepalive)
    speed: 40                     # rc magnitude for moves, % of full
    stall_s: 0.5                  # no fresh posture: hover ...
    stall_action: land            # ... and land once after stall_action_after_s of it
    stall_action_after_s: 10
    # mapping: the Tello's defaults use all nine postures: standby hover, takeoff, land,
    # up/down (height), left/right (sideways), forward/backward.

  - name: tb4
    type: turtlebot4
    mode: client                  # a client of zenoh-bridge-ros2dds (router on tcp/7447)
    connect: [tcp/192.168.1.20:7447]
    scouting: false               # only the endpoint above
    namespace: robot1             # Zenoh key robot1/cmd_vel (the bridge's -n /robot1)
    message: Twist                # Humble; TwistStamped on Jazzy
    linear_speed: 0.2             # m/s (at most 0.46)
    angular_speed: 0.5            # rad/s (at most 1.9)
    rate_hz: 10                   # cmd_vel while moving and while stopped
    mapping:                      # the defaults, written out: the square's edges and corners
      standby: stop
      forward: forward
      backward: backward
      left: turn_left             # the drone strafes left on the same posture; the ground robot turns
      right: turn_right
      # up, down, takeoff, land: the drone's alone; the ground robot stops on them

  - name: postures                # optional: the wearer on the same Zenoh router (uwbposed/w1/...)
    type: zenoh
    connect: [tcp/192.168.1.20:7447]
    key_file: w1.key              # sealed with the wearer's key (uwbposed bus-key w1.key)
