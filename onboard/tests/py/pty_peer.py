"""A serial line for the MAVLink serial test: opens a pseudo-terminal pair, prints the
terminal's path, then copies stdin (hex lines) to the line and the line's bytes to stdout
(hex lines), until stdin closes."""

import os
import pty
import select
import sys
import tty

master, slave = pty.openpty()
tty.setraw(slave)
tty.setraw(master)
print(os.ttyname(slave), flush=True)
stdin = sys.stdin.fileno()
pending = b""
while True:
    ready, _, _ = select.select([master, stdin], [], [], 0.05)
    if stdin in ready:
        # Unbuffered: select sees only what the file object has not read ahead.
        chunk = os.read(stdin, 65536)
        if not chunk:
            break
        pending += chunk
        *lines, pending = pending.split(b"\n")
        for line in lines:
            os.write(master, bytes.fromhex(line.decode().strip()))
    if master in ready:
        try:
            data = os.read(master, 4096)
        except OSError:
            break
        print(data.hex(), flush=True)
