"""Parts started with the service and given it: the control socket, systemd notify, the live view."""
