"""Shared test configuration: hypothesis profiles and a guard against calls that never return.

Hypothesis profiles (``HYPOTHESIS_PROFILE`` selects one; ``fast`` by default):

* ``fast``: 100 examples per property, no deadline (what ``make test`` and CI run);
* ``slow``: 2,000 examples per property, for a deeper search
  (``HYPOTHESIS_PROFILE=slow .venv/bin/python -m pytest tests/test_properties.py``).

``guarded`` (a fixture) runs ``opsim`` functions in a separate worker process, so that a call
which never returns (a Rust loop holding the GIL, which no in-process timeout can interrupt)
fails its test after a few seconds instead of stalling the whole run.
"""

from __future__ import annotations

import os
import pickle
import select
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings
from hypothesis.database import DirectoryBasedExampleDatabase

# failing examples are replayed from here on the next run (in the git-ignored .cache/)
_DB = DirectoryBasedExampleDatabase(Path(__file__).resolve().parents[1] / ".cache" / "hypothesis")
# The default profile is derandomized: the same examples every run, so CI is reproducible; the
# slow profile searches afresh each time.
settings.register_profile(
    "fast",
    max_examples=100,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile(
    "slow",
    max_examples=2000,
    deadline=None,
    database=_DB,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "fast"))


# --- guarded calls ---------------------------------------------------------------------------
_WORKER = r"""
import pickle, struct, sys, traceback
import numpy as np
import opsim

inp, out = sys.stdin.buffer, sys.stdout.buffer
sys.stdout = sys.stderr  # prints go to stderr, the protocol owns stdout

def call(path, args, kwargs):
    if path == "exec":  # run a code string; its 'result' variable is the answer
        ns = {"np": np, "opsim": opsim, **kwargs}
        exec(args[0], ns)
        return ns.get("result")
    obj = opsim
    for name in path.split("."):
        obj = getattr(obj, name)
    return obj(*args, **kwargs)

while True:
    head = inp.read(8)
    if len(head) < 8:
        break
    (size,) = struct.unpack("<Q", head)
    path, args, kwargs = pickle.loads(inp.read(size))
    try:
        reply = ("ok", call(path, args, kwargs))
    except BaseException as exc:  # reported to the test, which judges it
        reply = ("raised", type(exc).__name__, str(exc), traceback.format_exc())
    data = pickle.dumps(reply)
    out.write(struct.pack("<Q", len(data)) + data)
    out.flush()
"""


class Hang(AssertionError):
    """A guarded call did not return within its time limit."""


class Raised(Exception):
    """A guarded call raised; ``kind`` is the exception's class name."""

    def __init__(self, kind: str, message: str, tb: str):
        super().__init__(f"{kind}: {message}")
        self.kind, self.message, self.traceback = kind, message, tb


class Guarded:
    """Calls into ``opsim`` in a worker process, with a time limit per call.

    ``g("shape_match", rest, current, masses, mode="quadratic", timeout=5)`` returns what
    ``opsim.shape_match`` returns, raises :class:`Raised` when it raised (``kind`` is the
    exception's class name) and :class:`Hang` (an AssertionError, so the test fails) when it did
    not return in time; the worker is then killed and a fresh one serves the next call.
    ``g.exec(code, timeout=..., **names)`` runs a code string and returns its ``result``.
    """

    def __init__(self):
        self._proc = None

    def _start(self):
        env = dict(os.environ, RUST_BACKTRACE="0")
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _WORKER],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            env=env,
        )

    def _kill(self):
        if self._proc is not None:
            self._proc.kill()
            self._proc.wait()
            self._proc = None

    def _read(self, n: int, deadline: float) -> bytes:
        fd = self._proc.stdout.fileno()
        buf = b""
        while len(buf) < n:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                raise TimeoutError
            chunk = os.read(fd, n - len(buf))
            if not chunk:
                raise EOFError
            buf += chunk
        return buf

    def __call__(self, path: str, *args, timeout: float = 10.0, **kwargs):
        if self._proc is None or self._proc.poll() is not None:
            self._start()
        data = pickle.dumps((path, args, kwargs))
        self._proc.stdin.write(struct.pack("<Q", len(data)) + data)
        self._proc.stdin.flush()
        deadline = time.monotonic() + timeout
        try:
            (size,) = struct.unpack("<Q", self._read(8, deadline))
            reply = pickle.loads(self._read(size, deadline))
        except TimeoutError:
            self._kill()
            raise Hang(f"opsim.{path} did not return within {timeout:g} s (hang)") from None
        except EOFError:
            code = self._proc.wait()
            self._proc = None
            raise Raised("crash", f"the worker process died (exit status {code})", "") from None
        if reply[0] == "ok":
            return reply[1]
        raise Raised(*reply[1:])

    def exec(self, code: str, *, timeout: float = 10.0, **names):
        return self("exec", code, timeout=timeout, **names)

    def close(self):
        if self._proc is not None:
            self._proc.stdin.close()
            self._kill()


@pytest.fixture(scope="session")
def guarded():
    g = Guarded()
    yield g
    g.close()
