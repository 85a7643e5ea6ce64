# uwbposed: fly a Ryze/DJI Tello with body postures.
#   uwbposed check-config --config etc/tello.yaml   # validate, print the effective config
#   uwbposed run --config etc/tello.yaml
# The host must be on the Tello's Wi-Fi (the drone is 192.168.10.1).

source:
  serial:
    # A udev symlink per listener serial number (Segger J-Link, USB vendor 1366), e.g.
    #   SUBSYSTEM=="tty", ATTRS{idVendor}=="1366", ATTRS{serial}=="000760012345", SYMLINK+="uwb-listener"
    port: /dev/uwb-listener
    # TIERS's host code opens both boards 115200 7O2 (these defaults); the boards' UART is 8N1,
    # whose text reads intact through 7O2 (docs/tof-gate.md).
    baudrate: 115200
    bytesize: 7
    parity: O
    stopbits: 2
    # Node 1 of the TIERS ToF firmware starts every ranging cycle only once it reads 's' on its
    # own USB port: the gate feeds it (and sends 'r', a fresh sequence, on every (re)open).
    # Without it the listener prints one cycle, then nothing. Its line settings are the above.
    gate:
      port: /dev/uwb-node1        # node 1's udev symlink (its own J-Link serial number)
      # byte: s
      # reset_byte: r
      # reset_line: 8N1           # 'r' goes out 8N1: under 7O2 node 1 would read 0xF2 and ignore it

# model: ../models/default.onnx   # omitted: the bundled default model (relative to this file)

posture:
  # A posture is entered when it wins k of the last n frames (15 Hz) for hold_s;
  # takeoff and land need long_hold_s. Below min_confidence a frame does not vote
  # (null: the model's own threshold, from its metadata).
  n: 6
  k: 4
  k_exit: 2
  min_confidence: null
  hold_s: 0.0
  long_hold_s: 0.7

robots:
  - name: tello
    type: tello
    host: 192.168.10.1       # the drone
    port: 8889               # its SDK command port
    local_port: 8889         # ours, kept across reconnects: a Tello EDU answers only the first port it heard
                             # from (djitellopy binds 8889 too); a second tello on this host needs another
    state_port: 8890         # where the drone sends its state (battery, height); null: do not listen
    rate_hz: 10              # rc setpoints per second; also the keepalive (the drone lands after 15 s of silence)
    speed: 40                # rc magnitude for moves, % of full (0-100)
    # speed_ud: 60           # per axis: speed_lr, speed_fb, speed_ud, speed_yaw
    takeoff_timeout_s: 20    # takeoff answers when the drone is up
    land_timeout_s: 15
    answer_timeout_s: 3      # for `command`
    rc_drain_s: 0.3          # no rc this long before takeoff/land: an rc's answer in flight is dropped
    command_timeout_s: 25    # the runner's bound on one command: over rc_drain_s + takeoff/land + 1 s
    stall_s: 0.5             # no fresh posture for this long: hover (rc 0 0 0 0)
    stall_action: land       # ... and after stall_action_after_s of it, land once
    stall_action_after_s: 10
    # shutdown_action: land  # default: hover (the drone then lands by itself after 15 s)
    mapping:                 # posture -> action; these are the defaults (the paper uses all nine)
      standby: hover         # rc 0 0 0 0
      takeoff: takeoff       # sent once, only when landed; never re-sent
      land: land             # sent once, unless the drone is known to be landed
      up: up                 # rc 0 0 +speed 0
      down: down             # rc 0 0 -speed 0
      left: left             # rc -speed 0 0 0
      right: right           # rc +speed 0 0 0
      forward: forward       # rc 0 +speed 0 0
      backward: backward     # rc 0 -speed 0 0
      # also available: yaw_left, yaw_right, emergency (stops the motors: never map it lightly)
