# Two operators, two robots: the base station's daemon for alice's robot, a Tello EDU in
# station mode on the lab's Wi-Fi (each Tello is its own access point at 192.168.10.1 otherwise,
# and one host would need a Wi-Fi interface per drone).
#   uwbposed run --config etc/two-operators/robot-alice.yaml
#   uwbposed ctl --socket /run/uwbposed/robot-alice.sock hover     # this robot only
# A peer connected to both Pis: it joins whichever answers (bob's Pi may be off), and the live view
# lists both operators. It takes alice's postures only.

source:
  zenoh:
    wearer: alice
    take: posture
    mode: peer
    connect: [tcp/192.168.1.30:7447, tcp/192.168.1.31:7447]   # alice's Pi, bob's Pi
    scouting: false
    key_file: alice.key           # alice's key, alice's Pi's copy: only alice's daemon is followed

robots:
  - name: tello-alice
    type: tello
    host: 192.168.1.41            # the Tello EDU's address in station mode (`ap <ssid> <password>`)
    stall_s: 0.5
    stall_action: land
    stall_action_after_s: 10

control:
  socket: /run/uwbposed/robot-alice.sock   # two daemons on one host: a socket each

ui:
  listen: 127.0.0.1:8080
