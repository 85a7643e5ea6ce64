"""Tools for developers and for trying the project without hardware: the benchmark, the simulator
of a listener log, and stand-ins of a Tello and of the firmware's boards."""
