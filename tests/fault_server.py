"""A policy server process whose faults a test injects: ``python tests/fault_server.py FLAG``.

``python tests/fault_server.py FLAG COUNT`` also writes the number of requests answered so far
to the file COUNT after each one (a test in another process waits on it).

Serves :class:`panovla_jax.serving.server.PolicyServer` on 127.0.0.1 (a free port, printed as
``PORT <n>``) with a policy of known chunks: action ``[0]`` is 0.01 × the request number,
action ``[1]`` is 0.1 × the index in the chunk, the base drives at v_x = 0.195 m/s. While the file
FLAG exists every request is answered with an error (``inference failed``). SIGKILL and SIGSTOP
come from the test.
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
from pathlib import Path

# Run as a script: import this checkout's packages, not whichever the venv installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from panovla_jax import embodiment
from panovla_jax.policy import validate_observation
from panovla_jax.serving.server import PolicyServer

HORIZON = 10


class KnownChunks:
    def __init__(self, flag: str, count_file: str | None = None):
        self.flag = flag
        self.count_file = count_file
        self.requests = itertools.count(1)

    def validate(self, obs) -> dict:
        return validate_observation(obs)

    def infer(self, obs) -> dict:
        if os.path.exists(self.flag):
            raise RuntimeError("injected failure")
        n = next(self.requests)
        state = validate_observation(obs)["state"]
        chunk = np.zeros((HORIZON, embodiment.ACTION_DIM), np.float32)
        chunk[:, embodiment.ACTION.arm] = state[embodiment.STATE.arm]
        chunk[:, 0] = 0.01 * n
        chunk[:, 1] = 0.1 * np.arange(HORIZON)
        chunk[:, embodiment.ACTION.base.start] = 0.195
        if self.count_file:
            tmp = f"{self.count_file}.tmp"
            Path(tmp).write_text(str(n))
            os.replace(tmp, self.count_file)
        return {"actions": chunk, "policy_timing": {}}


class FaultServerProcess:
    """This file as its own process, as the tests run it: ``uri`` to connect to; create
    ``flag`` to make it answer errors; ``requests()`` counts the requests it has answered;
    ``close()`` ends it (after a SIGCONT, should the test have stopped it)."""

    def __init__(self, tmp: Path):
        self.flag, self.count_file = tmp / "fail", tmp / "count"
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), str(self.flag), str(self.count_file)],
            cwd=Path(__file__).resolve().parents[1],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1", "JAX_PLATFORMS": "cpu"},
        )
        line = self.proc.stdout.readline()
        assert line.startswith("PORT "), line
        self.uri = f"ws://127.0.0.1:{int(line.split()[1])}"

    def requests(self) -> int:
        try:
            return int(self.count_file.read_text())
        except (FileNotFoundError, ValueError):
            return 0

    def close(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGCONT)
            self.proc.kill()
        self.proc.wait()


def main() -> None:
    server = PolicyServer(
        KnownChunks(*sys.argv[1:3]), port=0, metadata={"action_horizon": HORIZON}, workers=1
    )
    server.serve_forever(ready=lambda s: print(f"PORT {s.port}", flush=True))


if __name__ == "__main__":
    main()
