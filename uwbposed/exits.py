"""The command line's exit codes, from sysexits.h, so scripts and systemd can tell failures apart
(systemd's unit does not restart on EX_CONFIG)."""

EX_OK = 0
EX_ABORTED = 1  # the user quit, or an operation was refused
EX_USAGE = 64
EX_DATAERR = 65
EX_NOINPUT = 66
EX_UNAVAILABLE = 69
EX_SOFTWARE = 70
EX_CANTCREAT = 73  # an output file cannot be created
EX_IOERR = 74
EX_NOPERM = 77
EX_CONFIG = 78
EX_INTERRUPTED = 130  # Ctrl-C outside the daemon's own handling (128 + SIGINT, as a shell reports it)
