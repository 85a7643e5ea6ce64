# The demo: replay the bundled simulated recording through the bundled model,
# to the console and to a stand-in Tello on 127.0.0.1 (started by `make demo`).
source:
  replay:
    file: ../uwbposed/data/demo.uwblog
    speed: 0          # 0 = as fast as possible, 1 = real time
wearer: simulated
robots:
  - name: console
    type: console
