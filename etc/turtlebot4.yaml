# uwbposed: drive a TurtleBot 4 with body postures, over Zenoh (no ROS on this machine).
#   uwbposed check-config --config etc/turtlebot4.yaml   # validate, print the effective config
#   uwbposed run --config etc/turtlebot4.yaml
# On the robot, zenoh-bridge-ros2dds runs as a router on tcp/7447 with namespace /robot1, e.g.
#   zenoh-bridge-ros2dds -n /robot1 -l tcp/0.0.0.0:7447
# The bridge's namespace prefixes the Zenoh key, not the ROS topic: the robot's /cmd_vel is the
# key robot1/cmd_vel, and our CDR on it reaches /cmd_vel (only once a ROS node subscribes it;
# `uwbposed ctl status` shows subscribed: true then). A robot that is itself namespaced (topics
# under /robot1, the TurtleBot 4's `robot_namespace`) has /robot1/cmd_vel: without -n that is
# the key robot1/cmd_vel too; with -n /fleet it is fleet/robot1/cmd_vel (namespace: fleet/robot1).

source:
  serial:
    # A udev symlink per listener serial number (Segger J-Link, USB vendor 1366), e.g.
    #   SUBSYSTEM=="tty", ATTRS{idVendor}=="1366", ATTRS{serial}=="000760012345", SYMLINK+="uwb-listener"
    port: /dev/uwb-listener
    # The TIERS drivers open the port as 115200 7O2; these are the defaults.
    baudrate: 115200
    bytesize: 7
    parity: O
    stopbits: 2
    gate:                         # node 1, fed 's' before every ranging cycle (docs/tof-gate.md)
      port: /dev/uwb-node1

# model: ../models/default.onnx   # omitted: the bundled default model (relative to this file)
wearer: w1                        # who wears the nodes (the posture stream below reports it too)

robots:
  - name: tb4
    type: turtlebot4
    mode: client                  # a client of the bridge's router (or peer, to join a peer mesh)
    connect: [tcp/192.168.1.20:7447]   # the robot's address; 7447 is the bridge's default port
    # listen: [tcp/0.0.0.0:7447]  # peers may listen too
    scouting: false               # multicast scouting off: only the endpoints above
    # tls:                        # for tls/<host>:<port> endpoints; passed to zenoh's transport/link/tls
    #   root_ca_certificate: /etc/uwbposed/zenoh-ca.pem
    #   connect_certificate: /etc/uwbposed/client.pem   # with enable_mtls: true on both ends
    #   connect_private_key: /etc/uwbposed/client.key
    #   enable_mtls: true
    namespace: robot1             # the key's prefix: the bridge's -n, then the robot's own ROS namespace;
                                  # key robot1/cmd_vel; "" gives cmd_vel (no leading/trailing '/')
    topic: cmd_vel
    message: Twist                # Twist on ROS 2 Humble; TwistStamped on Jazzy (TurtleBot 4 image 2.x),
                                  # or keep Twist and set topic: cmd_vel_unstamped. The bridge does not
                                  # check the type: a wrong one is misread by the robot.
    # frame_id: base_link         # header.frame_id of TwistStamped (default "")
    linear_speed: 0.2             # m/s for forward/backward; at most 0.46 (0.31 with the Create 3 safety on)
    angular_speed: 0.5            # rad/s for turn_left/turn_right; at most 1.9
    rate_hz: 10                   # cmd_vel messages per second, while moving and while stopped
    stall_s: 0.5                  # no fresh posture for this long: stop
    connect_timeout_s: 2.0        # one connect attempt (must be below command_timeout_s, default 3)
    reconnect_min_s: 0.5          # a lost or absent router is retried with backoff between these
    reconnect_max_s: 10.0
    mapping:                      # posture -> action; these are the defaults (the paper's ground robot)
      standby: stop               # zero twist (also the safe action, and the first message after a connect)
      forward: forward            # linear.x = +linear_speed
      backward: backward          # linear.x = -linear_speed
      left: turn_left             # angular.z = +angular_speed (counter-clockwise)
      right: turn_right           # angular.z = -angular_speed
      # up, down, takeoff, land are not mapped: the ground robot stops on them

  # The wearer for anyone on the Zenoh network (another daemon, a logger, a UI): the posture JSON
  # {"t", "posture", "confidence", "wearer"} on uwbposed/w1/posture at each change and at rate_hz,
  # every frame's ranges on uwbposed/w1/ranges, and the liveliness token uwbposed/w1/alive/<session>
  # (docs/zenoh.md, "The wearer on Zenoh").
  - name: postures
    type: zenoh
    connect: [tcp/192.168.1.20:7447]   # the same router
    key_file: w1.key              # every message sealed with the wearer's key (uwbposed bus-key w1.key);
                                  # a follower takes nothing else. Off loopback, no key needs insecure: true
    # key: uwbposed/posture       # the posture JSON's key (default uwbposed/<wearer>/posture)
    # wearer: w1                  # default: the top-level wearer
    rate_hz: 10                   # heartbeat: a daemon driving robots from it needs one within stall_s
