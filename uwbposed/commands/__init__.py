"""What the commands do beyond parsing: recording, guided enrollment, the demo."""
