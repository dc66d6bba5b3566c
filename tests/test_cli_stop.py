"""A stop (SIGTERM, Ctrl-C) of a treecore command that arrives while numba compiles is
raised once the compile is done, not inside numba's compiler (``cli._StopWhenSafe``)."""
import subprocess
import sys

SCRIPT = r"""
import os, signal
import numpy as np
import numba
from numba.core import event
from treecore import cli

cli._stops.install()
sent = []

class StopOnCompile(event.Listener):   # the stop arrives as numba starts compiling
    def on_start(self, ev):
        if not sent:
            sent.append(1)
            os.kill(os.getpid(), signal.{signal})

    def on_end(self, ev):
        pass

event.register("numba:compile", StopOnCompile())

@numba.njit(cache=False)
def double_sum(x):
    s = 0.0
    for i in range(x.shape[0]):
        s += x[i] * 2.0
    return s

try:
    double_sum(np.ones(3))
    print("not stopped")
except {stop}:
    print("stopped, compiled", len(double_sum.signatures), "then", double_sum(np.ones(3)))
"""


def _run(signal: str, stop: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", SCRIPT.format(signal=signal, stop=stop)],
                          capture_output=True, text=True, timeout=120)


def test_a_sigterm_during_a_compile_is_raised_when_the_compile_is_done():
    # raised at once it stopped numba half-way: once in 16 stops of a cold run a RuntimeError
    # "no compiled object yet" and its traceback came instead of "terminated"
    r = _run("SIGTERM", "cli.Terminated")
    assert r.stdout.strip() == "stopped, compiled 1 then 6.0", (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr


def test_a_ctrl_c_during_a_compile_is_raised_when_the_compile_is_done():
    r = _run("SIGINT", "KeyboardInterrupt")
    assert r.stdout.strip() == "stopped, compiled 1 then 6.0", (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
