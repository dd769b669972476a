"""Two hostile clients of a policy server, as their own process, for a fixed time:
``python tests/hostile_clients.py URI SECONDS PAUSE``.

One sends 200 MB messages (the server refuses them from the frame header and drops that
connection, so it reconnects each time); the other
sends observations with a 5 MB prompt (answered with an error, the connection kept). Each waits
PAUSE seconds between messages: the test is about stalls, not about sharing two CPU cores with a
sender at full speed. Prints ``{"big": n, "big_closed": n, "prompt": n, "prompt_refused": n}``
as JSON at the end (``big_closed``: cut off by the server before the payload was all sent).
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

# Run as a script: import this checkout's packages, not whichever the venv installed.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from panovla_jax import embodiment
from panovla_jax.serving import protocol
from panovla_jax.serving.client import PolicyClient, ServerError, open_connection


def observation(prompt: str, pano_h: int = 16) -> dict:
    return {
        "images": {c: np.zeros((28, 28, 3), np.uint8) for c in embodiment.LOCAL_CAMERAS},
        "pano": np.zeros((pano_h, 2 * pano_h, 3), np.uint8),
        "state": np.zeros(embodiment.STATE_DIM, np.float32),
        "prompt": prompt,
    }


def main() -> None:
    uri, seconds, pause = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    end = time.monotonic() + seconds
    counts = {"big": 0, "big_closed": 0, "prompt": 0, "prompt_refused": 0}
    # 200 MB in one binary frame, streamed as a client sends it: the header announces the size,
    # then the payload follows (mask key 0, so the zero payload needs no masking work here).
    size = 200 * 10**6
    header = bytes([0x82, 0x80 | 127]) + size.to_bytes(8, "big") + bytes(4)
    block = bytes(2**20)

    def send_big():
        while time.monotonic() < end:
            ws = open_connection(uri, open_timeout=10)
            ws.recv()
            counts["big"] += 1
            sent_all = False
            try:
                ws.socket.sendall(header)
                for _ in range(size // len(block)):
                    ws.socket.sendall(block)
                sent_all = True
            except OSError:  # reset by the server: it did not read the payload
                pass
            counts["big_closed"] += not sent_all
            ws.close_socket()
            time.sleep(pause)

    def send_prompt():
        msg = protocol.packb(observation("x" * (5 * 2**20)))
        with PolicyClient(uri) as client:
            while time.monotonic() < end:
                counts["prompt"] += 1
                try:
                    client.send_raw(msg, timeout=30)
                except ServerError as e:
                    counts["prompt_refused"] += "bytes" in str(e)
                time.sleep(pause)

    threads = [threading.Thread(target=send_big), threading.Thread(target=send_prompt)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    print(json.dumps(counts, indent=None), flush=True)


if __name__ == "__main__":
    main()
