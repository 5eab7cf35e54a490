"""`tetherlab serve` stopped with Ctrl-C: quiet, status 0 (a real server process, SIGINT)."""

from __future__ import annotations

import signal
import tempfile

from app.server import free_port, spawn, stop, wait_healthy


def test_ctrl_c_stops_the_server_quietly_with_status_0() -> None:
    port = free_port()
    with tempfile.TemporaryFile() as log:
        proc = spawn(port, log_file=log, env={"TETHERLAB_VISER": "0"})
        try:
            wait_healthy(f"http://127.0.0.1:{port}", proc, timeout_s=60.0)
            proc.send_signal(signal.SIGINT)
            assert proc.wait(30) == 0
        finally:
            stop(proc)
        log.seek(0)
        output = log.read().decode("utf-8", "replace")
    assert "Traceback" not in output and "KeyboardInterrupt" not in output, output
