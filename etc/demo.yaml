# The demo's config: replay the bundled simulated recording through the bundled model, to the
# console and to a stand-in Tello on 127.0.0.1 (no drone needed). Start the stand-in first, in
# another terminal; it prints every datagram the daemon sends and answers like a drone:
#   uwbposed standin tello
#   uwbposed run --config etc/demo.yaml
# Without the stand-in the tello robot is reported unreachable and retried; the console goes on.
# (`make demo`, i.e. `uwbposed demo`, does the same with a stand-in Tello of its own.)
source:
  replay:
    file: ../uwbposed/data/demo.uwblog
    speed: 1          # 1 = real time, 0 = as fast as possible
wearer: simulated
robots:
  - name: console
    type: console
  - name: tello
    type: tello
    host: 127.0.0.1   # `uwbposed standin tello` (a real drone is 192.168.10.1)
    port: 8889
    local_port: 0     # the stand-in holds 8889 on this host; a real drone: leave the default 8889
