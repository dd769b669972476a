"""The robot's control loop against a policy server, with a safe stop on every server fault.

:func:`run_episode` drives a :class:`~panovla_jax.serving.robot_adapter.RobotAdapter` at 25 Hz
from a server's action chunks, as openpi's ActionChunkBroker does: one request per
``steps_per_chunk`` control steps, that many of the chunk's actions executed in order.

Every request has a deadline. While a chunk runs, the robot's last command stands during the
wait for the next one, so the deadline is what bounds a stale command: by default the chunk's
unused actions (``H - steps_per_chunk``, what the policy planned past the executed ones) plus
``margin_periods`` control periods. On a fault -- the server is gone (connection refused or
closed, e.g. a killed process), hangs (no reply by the deadline, e.g. a stopped process) or
answers with an error -- the loop at once commands zero base velocity and holds the arms
(``adapter.stop()``, ``adapter.hold()``), logs one line saying why, and retries on a new
connection with exponential backoff. While held, and before the first chunk, the robot has
nothing standing, so those requests wait ``held_timeout_s``. It resumes only on a fresh chunk
from a successful reply, never on what was left of the old one. When no chunk has come for
``give_up_s`` the episode ends as a fault. Whatever ends the loop (normal end, fault, an
exception, Ctrl-C), the robot is stopped and held last.

With ``ensemble`` set, each step executes the temporal ensemble of the live chunks
(:class:`~panovla_jax.chunk_ensemble.TemporalEnsemble`, ACT's rule) instead of the current
chunk's next action; a fault forgets every chunk, so the robot resumes on the fresh one alone.

The returned :class:`Outcome` tells a fault from a normal end (:attr:`Outcome.exit_code`).
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import threading
import time
from collections.abc import Callable

import numpy as np
import websockets

from panovla_jax import embodiment
from panovla_jax.chunk_ensemble import TemporalEnsemble
from panovla_jax.serving.client import RequestTimeout, ServerError

log = logging.getLogger(__name__)

# Outcome.status values.
COMPLETED = "completed"  # the step limit or the adapter's own end (``adapter.done``), no fault
RECOVERED = "recovered"  # ended normally, but faults happened on the way (robot held meanwhile)
FAULT = "fault"  # ended because no fresh chunk came within give_up_s
# Exit codes of an entry point for each status (2 is argparse's usage error).
EXIT_CODES = {COMPLETED: 0, RECOVERED: 3, FAULT: 4}


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    """How the loop paces itself and treats a failing server."""

    steps_per_chunk: int = 8  # actions executed per chunk (one request per this many steps)
    max_steps: int = 250  # control steps executed before the episode ends
    realtime: bool = True  # pace ticks to the 25 Hz wall clock (False: as fast as possible)
    # Deadline of a request while a command stands (s); None: the chunk's unused actions plus
    # margin_periods control periods.
    request_timeout_s: float | None = None
    margin_periods: int = 3  # control periods of slack in the default deadline
    held_timeout_s: float = 5.0  # deadline of a request while the robot is stopped and held
    backoff_s: float = 0.2  # first wait before a retry
    backoff_max_s: float = 2.0  # the wait doubles per failed retry up to this
    give_up_s: float = 30.0  # a fault lasting this long without a fresh chunk ends the episode
    # Decay of the temporal ensemble of overlapping chunks (chunk_ensemble); None: each chunk's
    # actions in order, openpi's broker.
    ensemble: float | None = None

    def __post_init__(self):
        if self.steps_per_chunk < 1:
            raise ValueError(f"steps_per_chunk must be >= 1, got {self.steps_per_chunk}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.request_timeout_s is not None and self.request_timeout_s <= 0:
            raise ValueError(f"request_timeout_s must be > 0, got {self.request_timeout_s}")
        for name in ("held_timeout_s", "backoff_s", "backoff_max_s", "give_up_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")

    def deadline_s(self, action_horizon: int) -> float:
        """The deadline of a request made while a chunk of ``action_horizon`` actions runs."""
        if self.request_timeout_s is not None:
            return self.request_timeout_s
        spare = max(int(action_horizon) - self.steps_per_chunk, 0)
        return (spare + self.margin_periods) * embodiment.CONTROL_DT


@dataclasses.dataclass
class Fault:
    """One failed request."""

    step: int  # control steps executed before it
    kind: str  # "lost" (no connection), "timeout" (no reply by the deadline), "error" (refused)
    message: str  # one line


@dataclasses.dataclass
class Outcome:
    """How an episode went; :attr:`exit_code` is what an entry point returns."""

    status: str  # COMPLETED, RECOVERED or FAULT
    reason: str  # one line: why it ended
    steps: int = 0  # actions executed
    chunks: int = 0  # fresh chunks received
    late_ticks: int = 0  # ticks whose work overran the control period
    held_s: float = 0.0  # wall time spent stopped and held on faults
    faults: list[Fault] = dataclasses.field(default_factory=list)
    request_ms: list[float] = dataclasses.field(default_factory=list)  # successful requests

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.status]

    def summary(self) -> dict:
        """JSON-ready counts and timings."""
        lat = self.request_ms
        return {
            "status": self.status,
            "reason": self.reason,
            "exit_code": self.exit_code,
            "steps": self.steps,
            "robot_time_s": self.steps * embodiment.CONTROL_DT,
            "chunks": self.chunks,
            "request_ms_p50": float(np.percentile(lat, 50)) if lat else None,
            "request_ms_max": float(np.max(lat)) if lat else None,
            "late_ticks": self.late_ticks,
            "held_s": self.held_s,
            "faults": [dataclasses.asdict(f) for f in self.faults],
        }


def _accepts_timeout(client) -> bool:
    try:
        return "timeout" in inspect.signature(client.infer).parameters
    except (TypeError, ValueError):
        return False


def infer_with_deadline(client, obs: dict, timeout: float) -> dict:
    """``client.infer(obs)`` within ``timeout`` seconds, else :class:`RequestTimeout`.

    Our :class:`~panovla_jax.serving.client.PolicyClient` enforces it on the socket; any other
    client (openpi's has no deadline) is called on a helper thread that is abandoned on timeout
    (the caller must then drop that client).
    """
    if _accepts_timeout(client):
        return client.infer(obs, timeout=timeout)
    box: dict = {}

    def call():
        try:
            box["reply"] = client.infer(obs)
        except BaseException as e:  # handed to the waiting thread
            box["error"] = e

    worker = threading.Thread(target=call, name="infer", daemon=True)
    worker.start()
    worker.join(timeout)
    if worker.is_alive():
        raise RequestTimeout(f"no reply within {timeout:.3g} s")
    if "error" in box:
        raise box["error"]
    return box["reply"]


def _classify(error: BaseException) -> tuple[str, str] | None:
    """(kind, one line) for a server fault; None for anything else (a bug: re-raised)."""
    if isinstance(error, RequestTimeout):
        return "timeout", f"server hung: {error}"
    if isinstance(error, ServerError):
        return "error", f"server refused the request: {error}"
    if isinstance(error, websockets.ConnectionClosed):
        return "lost", f"connection to the server lost ({error})"
    if isinstance(error, ConnectionError | OSError):
        return "lost", f"server unreachable: {error}"
    if isinstance(error, RuntimeError) and "inference server" in str(error):
        return "error", f"server refused the request: {error}"  # openpi's client
    return None


def _close(client) -> None:
    if client is not None and hasattr(client, "close"):
        try:
            client.close()
        except Exception:  # a dead connection may fail to close; it is dropped either way
            pass


def _checked_chunk(reply, steps_per_chunk: int) -> np.ndarray:
    chunk = np.asarray(reply["actions"], np.float32) if isinstance(reply, dict) else None
    if chunk is None or chunk.ndim != 2 or chunk.shape[0] < steps_per_chunk:
        shape = None if chunk is None else chunk.shape
        raise ServerError(
            f"reply has actions of shape {shape}; need [H >= {steps_per_chunk}, "
            f"{embodiment.ACTION_DIM}]"
        )
    if chunk.shape[1] != embodiment.ACTION_DIM or not np.all(np.isfinite(chunk)):
        raise ServerError(f"reply actions are not finite [H, {embodiment.ACTION_DIM}]")
    return chunk


def run_episode(
    adapter,
    connect: Callable[[], object],
    *,
    prompt: str,
    config: RuntimeConfig = RuntimeConfig(),
    client=None,
    action_horizon: int | None = None,
    on_step: Callable[[int], None] | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> Outcome:
    """Run one episode; returns its :class:`Outcome` (faults never raise).

    adapter: a RobotAdapter (``read_observation``, ``apply``, ``stop``, ``hold``; optional
      ``done``). connect: makes a new client (``infer(obs[, timeout]) -> {"actions": [H, 17]}``),
      called after a fault; ``client``: one already open (else ``connect()`` makes the first).
      action_horizon: H of the server (its metadata); None takes it from the first chunk.
      on_step(steps): called after each executed action (a progress bar).
    Exceptions of the adapter itself, and Ctrl-C, propagate after the robot is stopped and held.
    """
    out = Outcome(status=COMPLETED, reason="")
    horizon = action_horizon
    fault_since: float | None = None  # when the current fault began
    backoff = config.backoff_s
    chunk: np.ndarray | None = None
    index = 0
    ensemble = None if config.ensemble is None else TemporalEnsemble(config.ensemble)

    def safe_stop(why: str | None) -> None:
        adapter.stop()
        adapter.hold()
        if why:
            log.warning("robot stopped and held at step %d: %s", out.steps, why)

    try:
        while out.steps < config.max_steps:
            tick = clock()
            if chunk is None:
                # Nothing stands before the first chunk or while held: no need to hurry then.
                at_rest = fault_since is not None or out.chunks == 0
                timeout = (
                    config.held_timeout_s
                    if at_rest or horizon is None
                    else config.deadline_s(horizon)
                )
                t0 = time.perf_counter()
                try:
                    if client is None:
                        client = connect()
                    obs = adapter.read_observation()
                    obs["prompt"] = prompt
                    reply = infer_with_deadline(client, obs, timeout)
                    new_chunk = _checked_chunk(reply, config.steps_per_chunk)
                except Exception as e:
                    what = _classify(e)
                    if what is None:
                        raise
                    kind, message = what
                    out.faults.append(Fault(step=out.steps, kind=kind, message=message))
                    if kind != "error":  # a refused request leaves the connection usable
                        _close(client)
                        client = None
                    now = clock()
                    if ensemble is not None:
                        ensemble.reset()  # resume on the fresh chunk, not on old plans
                    if fault_since is None:
                        fault_since = now
                        safe_stop(message)
                    else:
                        safe_stop(None)  # re-asserted: a driver may time out its last stop
                        log.warning("retry failed: %s", message)
                    if now - fault_since >= config.give_up_s:
                        out.status = FAULT
                        out.reason = (
                            f"no fresh chunk for {now - fault_since:.1f} s (last: {message})"
                        )
                        out.held_s += now - fault_since
                        return out
                    sleep(min(backoff, max(config.give_up_s - (now - fault_since), 0.0)))
                    backoff = min(backoff * 2, config.backoff_max_s)
                    continue
                out.request_ms.append((time.perf_counter() - t0) * 1000.0)
                if fault_since is not None:
                    held_for = clock() - fault_since
                    out.held_s += held_for
                    log.warning("resumed on a fresh chunk after %.1f s held", held_for)
                    fault_since, backoff = None, config.backoff_s
                chunk, index = new_chunk, 0
                horizon = horizon or chunk.shape[0]
                out.chunks += 1
                if ensemble is not None:
                    ensemble.add(out.steps, chunk[None])
            adapter.apply(chunk[index] if ensemble is None else ensemble.action(out.steps)[0])
            index += 1
            if index >= config.steps_per_chunk:
                chunk = None
            out.steps += 1
            if on_step is not None:
                on_step(out.steps)
            if getattr(adapter, "done", False):
                break
            spare = embodiment.CONTROL_DT - (clock() - tick)
            if spare < 0:
                out.late_ticks += 1
            elif config.realtime:
                sleep(spare)
        if out.faults:
            out.status = RECOVERED
            out.reason = f"ended after {out.steps} steps; {len(out.faults)} failed request(s)"
        else:
            out.reason = f"ended after {out.steps} steps"
        return out
    finally:
        safe_stop(None)
        _close(client)
