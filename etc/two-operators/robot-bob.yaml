# Two operators, two robots: the base station's daemon for bob's robot, a TurtleBot 4. It takes
# bob's ranges and classifies them with a model enrolled for bob (uwbposed enroll), where alice's
# daemon takes her Pi's postures: either works for either operator.
#   uwbposed run --config etc/two-operators/robot-bob.yaml
#   uwbposed ctl --socket /run/uwbposed/robot-bob.sock hover

source:
  zenoh:
    wearer: bob
    take: ranges
    mode: peer
    connect: [tcp/192.168.1.30:7447, tcp/192.168.1.31:7447]
    scouting: false
    key_file: bob.key             # bob's key, bob's Pi's copy: only bob's daemon is followed

# model: /var/lib/uwbposed/bob.onnx   # bob's enrolled model (omitted: the bundled default model)

robots:
  - name: tb4-bob
    type: turtlebot4
    connect: [tcp/192.168.1.20:7447]   # the robot's zenoh-bridge-ros2dds
    namespace: robot1
    message: Twist
    stall_s: 0.5

control:
  socket: /run/uwbposed/robot-bob.sock

ui:
  listen: 127.0.0.1:8081          # a port each
