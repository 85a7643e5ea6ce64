# uwbposed on a robot host, for a wearer with postures of their own (docs/vocabulary.md): their Pi
# runs a model trained on their recordings (`uwbposed collect`, `uwbposed train`) and publishes
# its classes on Zenoh; this daemon maps them. Here the wearer's model knows standby, takeoff,
# land, climb, sink, spin, home and stop_now.
#   uwbposed check-config --config etc/vocabulary-robots.yaml
#   uwbposed run --config etc/vocabulary-robots.yaml
# With a model here (a listener plugged into this host), check-config refuses a mapping naming a
# class the model lacks and warns of the model's classes no robot maps (they hold still). Here
# the classes are the remote model's: any name of the right shape is taken, and a class the
# mapping does not name holds the robots still.

source:
  zenoh:
    wearer: w1
    take: posture
    mode: client
    connect: [tcp/192.168.1.30:7447]   # the wearer's Pi
    scouting: false
    key_file: w1.key              # the wearer's key, the Pi's copy (etc/pi-listener.yaml)

posture:
  # Not used here (the wearer's Pi debounces); on the Pi, a class mapped to a manoeuvre (a ONCE
  # action: takeoff, land, a flip, dock, emergency) needs long_hold_s, found from its robots'
  # mappings. A Pi that only publishes cannot know what the robots here do with a class: list
  # the wearer's manoeuvre classes in its posture.long_hold (etc/pi-listener.yaml).
  long_hold: [takeoff, land, spin, home, stop_now]

robots:
  - name: tello
    type: tello
    host: 192.168.10.1
    stall_action: land
    mapping:                 # the defaults for the classes of the nine (standby: hover, ...), and these:
      climb: up              # rc 0 0 +speed 0
      sink: down
      spin: flip_back        # SDK `flip b`: once, in the air only, after the rc stream pauses
      stop_now: emergency    # the motors stop in the air: only after confirm_s, never a fail-safe
    confirm_s:
      emergency: 2.0         # held, sure and unbroken, this long (at least 1.5 s)

  - name: tb4
    type: turtlebot4
    connect: [tcp/192.168.1.20:7447]   # the robot's zenoh-bridge-ros2dds
    namespace: robot1
    mapping:
      climb: forward
      sink: backward
      spin: turn_left        # a rotation in place at angular_speed
      home: dock             # the Create 3's /dock action, through the bridge's queryables
      takeoff: undock        # the same posture leaves the dock
    dock_timeout_s: 60
