"""Views located in processes of their own, so that each runs on its own core.

A view's work is about a hundred short calls (OpenCV filters and compiled
kernels of 10-100 us, with Python between them); threads in one process take the
interpreter's lock in turns between those calls and give no speed-up, separate
processes do. The images stay where they are: a `ViewProcess` is sent a
reference into shared memory (`probe.shared`) and returns the view's result,
whose arrays (60 of them for five spheres, about 300 kB) come back through a
shared block of their own and only the rest through the pipe (pickle protocol 5's
out-of-band buffers).
"""

from __future__ import annotations

import fcntl
import logging
import multiprocessing
import pickle
import threading
import time
import weakref
from typing import Any, Callable

import numpy as np

from probe.shared import Attached, Staging, reference, shared_empty

log = logging.getLogger(__name__)

# Seconds a view process may take to start (interpreter, numpy, OpenCV, cached kernels).
START_TIMEOUT_S = 120.0
# Seconds each side polls for the other's message before it sleeps: on a virtual machine a
# sleeping process took 0.2-0.5 ms to wake, a tenth of a view, and frames fed at 60 Hz paid about
# 1 ms each with a 5 ms poll. This covers a camera's frame interval down to 50 Hz; the view
# process keeps a core busy for that long after each frame.
SPIN_S = 0.02
# Bytes of the block a view process returns its result's arrays through; a larger result goes
# whole through the pipe.
RESULT_BYTES = 8 << 20
# Each array's place in that block is a multiple of this (aligned for any type).
_ALIGN = 64
# The message that asks a view process to stop polling.
_REST = "rest"


class ViewProcessError(RuntimeError):
    """A view process stopped or could not start."""


class ViewProcess:
    """One worker process that runs ``job(*context, image, *args)`` on images it is sent.

    ``job`` must be a module-level function (it is sent by name); ``context`` is sent
    once, at start. `submit` sends one image and the call's arguments and returns at
    once; `result` waits for the answer (the job's exception is raised here).
    """

    def __init__(self, job: Callable, context: tuple, *, name: str = "spherecmm-view",
                 spin_s: float = SPIN_S) -> None:
        ctx = multiprocessing.get_context("spawn")
        requests, self._requests = ctx.Pipe(duplex=False)
        self._results, results = ctx.Pipe(duplex=False)
        # A result sent whole through the pipe (a search's, or one too large for the shared block)
        # then mostly fits in it: the worker need not wait for this process to read it.
        for conn in (requests, results):
            _widen(conn)
        self._spin_s = float(spin_s)
        self._arrays = shared_empty((RESULT_BYTES,), np.uint8)
        self._process = ctx.Process(target=_serve, args=(requests, results, job, context, self._spin_s,
                                                         reference(self._arrays)), name=name, daemon=True)
        self._process.start()
        requests.close()
        results.close()
        self._staging = Staging()
        self._ready = False
        self._busy = False
        self._lock = threading.Lock()
        self._finalizer = weakref.finalize(self, _stop, self._requests, self._results, self._process)

    @property
    def pid(self) -> int:
        return self._process.pid

    @property
    def alive(self) -> bool:
        return self._process.is_alive()

    def submit(self, image, *args: Any) -> None:
        with self._lock:
            if self._busy:
                raise RuntimeError("a view process takes one call at a time")
            self._wait_ready()
            try:
                ref = self._staging.ref(image)
            except OSError as exc:
                raise ViewProcessError(f"no shared memory for view process {self._process.name}: {exc}") from None
            try:
                self._requests.send((ref, args))
            except (OSError, EOFError) as exc:
                raise ViewProcessError(f"view process {self._process.name} stopped: {exc}") from None
            self._busy = True

    def result(self) -> Any:
        with self._lock:
            if not self._busy:
                raise RuntimeError("no call was submitted")
            self._busy = False
            _spin(self._results, self._spin_s)
            status, value = self._receive()
        if status == "error":
            raise value
        if status == "ok-arrays":
            payload, spans = value
            # Copied out: the block is written again by the next call.
            value = pickle.loads(payload, buffers=[bytearray(self._arrays[a:a + n]) for a, n in spans])
        return value

    def rest(self) -> None:
        """Stop the view process polling for the next call until that call comes (when the caller
        turns to other work, which the polling core would slow)."""
        with self._lock:
            if self._busy or not self._process.is_alive():
                return
            try:
                self._requests.send(_REST)
            except (OSError, EOFError):
                pass

    def close(self) -> None:
        self._finalizer()

    def _wait_ready(self) -> None:
        if self._ready:
            return
        if not self._results.poll(START_TIMEOUT_S):
            raise ViewProcessError(f"view process {self._process.name} did not start in {START_TIMEOUT_S:.0f} s")
        status, value = self._receive()
        if status != "ready":
            raise ViewProcessError(f"view process {self._process.name} could not start: {value}")
        self._ready = True

    def _receive(self) -> tuple[str, Any]:
        try:
            return self._results.recv()
        except (OSError, EOFError):
            raise ViewProcessError(f"view process {self._process.name} stopped "
                                   f"(exit code {self._process.exitcode})") from None


# Bytes a pipe may hold; Linux lets any process raise its pipes to /proc/sys/fs/pipe-max-size (1 MiB).
PIPE_BYTES = 1 << 20


def _widen(conn) -> None:
    try:
        fcntl.fcntl(conn.fileno(), fcntl.F_SETPIPE_SZ, PIPE_BYTES)
    except (OSError, AttributeError):
        log.debug("pipe size left at the system's default")


def _stop(requests, results, process) -> None:
    try:
        requests.send(None)
    except (OSError, EOFError, ValueError):
        pass
    process.join(timeout=5.0)
    if process.is_alive():
        process.terminate()
        process.join(timeout=5.0)
    requests.close()
    results.close()


def _spin(conn, seconds: float) -> None:
    """Poll ``conn`` for up to ``seconds`` (returns at once when a message is there)."""
    if seconds <= 0 or conn.poll(0):
        return
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        if conn.poll(0):
            return


def _serve(requests, results, job: Callable, context: tuple, spin_s: float, arrays_ref) -> None:
    """The worker's loop: map each image, run the job, send back ("ok-arrays", (pickle, spans)) with
    the result's arrays in the shared block at ``spans`` (offset, bytes), ("ok", result) when they do
    not fit, or ("error", exc)."""
    import cv2

    # One core per view: OpenCV's own threads would only compete with the other views.
    cv2.setNumThreads(1)
    attached = Attached()
    arrays = attached.array(arrays_ref)
    try:
        results.send(("ready", None))
        poll = True
        while True:
            if poll:
                _spin(requests, spin_s)
            try:
                message = requests.recv()
            except (EOFError, OSError):
                return
            if message is None:
                return
            # A rest: no polling until the next call (the caller is busy with other work).
            poll = message != _REST
            if not poll:
                continue
            ref, args = message
            try:
                out = ("ok", job(*context, attached.array(ref), *args))
            except Exception as exc:  # the caller gets the job's own exception
                out = ("error", exc)
            try:
                if out[0] == "ok":
                    out = _through(arrays, out[1])
                results.send(out)
            except (TypeError, AttributeError, pickle.PicklingError) as exc:
                results.send(("error", RuntimeError(f"view process result could not be sent: {exc}")))
            del out
    finally:
        attached.close()


def _through(arrays: np.ndarray, result: Any) -> tuple[str, Any]:
    """The message for a result: its pickle with its arrays' bytes written into ``arrays``, or the
    result itself when they do not fit."""
    buffers: list[pickle.PickleBuffer] = []
    payload = pickle.dumps(result, protocol=5, buffer_callback=buffers.append)
    spans, at = [], 0
    for buffer in buffers:
        raw = buffer.raw()
        if at + raw.nbytes > arrays.size:
            return "ok", result
        arrays[at:at + raw.nbytes] = np.frombuffer(raw, np.uint8)
        spans.append((at, raw.nbytes))
        at += -(-raw.nbytes // _ALIGN) * _ALIGN
    return "ok-arrays", (payload, spans)
