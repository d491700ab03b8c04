"""Nothing outlives its launcher: a lifeline pipe from every launcher to each of its children.

A launcher (cellrt.launch.ProcessGroup) gives each child the read end of a pipe as its stdin and
keeps the write end. The child watches it on a thread (`watch`): end of file means either the
launcher asks it to stop (`ask_to_stop`: it writes STOP, then closes the pipe: the ordered
shutdown, before any signal), or the launcher is gone, however it died (the kernel closes a dead
process's files, SIGKILL included; a dead launcher wrote no STOP). Both end the child's main loop
exactly as SIGTERM does (devices stopped, log closed, sessions closed). When the launcher is gone, a backstop ends the process hard after
`ORPHAN_EXIT_S` if its own shutdown hangs, first killing what it started itself and registered
(`at_backstop`), so no child is left behind.

Why the token and not the parent's pid: the kernel closes a dying process's files before it
reparents its children, and a launcher with several threads is not reparented from until its last
thread is gone, so a child that reads the end of file may still see the launcher as its parent.
Told by the pid alone, a loaded machine took that for an ordered stop now and then: no backstop,
and the child outlived its launcher by seconds.

Why a pipe rather than PR_SET_PDEATHSIG alone: the kernel sends that signal when the *thread*
that forked the child ends, not the process (a launcher that starts children from a worker
thread would kill them when the thread returns), and it needs the signal handler to run; the
pipe works from any thread and tells "asked to stop" from "orphaned". We set PR_SET_PDEATHSIG to
SIGTERM as well where the child was started from the launcher's main thread (the usual case), so
even a child that never reaches `watch` hears of its launcher's death.

Launchers themselves (`cellrt dry-run`, `cellrt run`, `cellrt fake-cell up`) treat SIGTERM and
SIGHUP like Ctrl-C (`interrupt_on_signals`): the arm is stopped and the log closed, in order.
"""

from __future__ import annotations

import _thread
import contextlib
import logging
import os
import signal
import stat
import threading
from collections.abc import Callable, Iterator
from typing import IO

log = logging.getLogger("cellrt.bus.lifeline")

LIFELINE_ENV = "CELLRT_LIFELINE"  # "<launcher pid>:<1 if PR_SET_PDEATHSIG is wanted>"
ORPHAN_EXIT_S = 2.5  # a child whose launcher died exits at the latest this long after
STOP = b"stop\n"  # what a launcher writes on a lifeline before it closes it to ask the child to stop
_PR_SET_PDEATHSIG = 1
_last_rites: list[Callable[[], None]] = []


def at_backstop(rite: Callable[[], None]) -> None:
    """Run `rite` just before the backstop ends this orphaned process: for processes of our own that
    the kernel would leave behind (a driver's ur_rtde worker). Quick, no waiting: a kill, not a close."""
    _last_rites.append(rite)


def _backstop() -> None:
    for rite in list(_last_rites):
        with contextlib.suppress(BaseException):
            rite()
    os._exit(3)


def child_env(from_main_thread: bool) -> dict[str, str]:
    """The environment entry a launcher gives a child whose stdin is its lifeline."""
    return {LIFELINE_ENV: f"{os.getpid()}:{1 if from_main_thread else 0}"}


def _claim() -> int | None:
    """In a child: the launcher's pid if our stdin is its lifeline (the entry is removed, so a
    process we start ourselves does not take our stdin for its own lifeline)."""
    raw = os.environ.pop(LIFELINE_ENV, "")
    if not raw:
        return None
    pid_s, _, pdeath = raw.partition(":")
    try:
        launcher = int(pid_s)
        if not stat.S_ISFIFO(os.fstat(0).st_mode):
            return None
    except (ValueError, OSError):
        return None
    if pdeath == "1":
        _set_pdeathsig(signal.SIGTERM)
    return launcher


def _set_pdeathsig(sig: int) -> None:
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the pipe alone does the job
        pass


def watch(on_end: Callable[[], None]) -> bool:
    """Call `on_end` when the lifeline ends (asked to stop, or the launcher died); False when this
    process has no lifeline (started by hand or by a test)."""
    launcher = _claim()
    if launcher is None:
        return False

    def run() -> None:
        asked = b""
        with contextlib.suppress(OSError):
            while chunk := os.read(0, 4096):
                asked = (asked + chunk)[-len(STOP):]
        # Only a live launcher writes STOP; one that died after asking is caught by the parent check.
        orphaned = asked != STOP or os.getppid() != launcher
        if orphaned:
            log.error("the launcher (pid %d) is gone: stopping", launcher)
            backstop = threading.Timer(ORPHAN_EXIT_S, _backstop)
            backstop.daemon = True
            backstop.start()
        else:
            log.info("the launcher asks us to stop")
        on_end()

    # A launcher that died before we got here has closed the pipe already: the thread sees it at once.
    threading.Thread(target=run, name="lifeline", daemon=True).start()
    return True


def ask_to_stop(pipe: IO[bytes] | None) -> None:
    """In a launcher: ask the child at the other end of `pipe` (its lifeline) to stop, in order."""
    if pipe is None or pipe.closed:  # asked already
        return
    with contextlib.suppress(OSError):
        pipe.write(STOP)
        pipe.flush()
    with contextlib.suppress(OSError):  # a child that is gone already: nothing to ask
        pipe.close()


@contextlib.contextmanager
def interrupt_on_signals() -> Iterator[None]:
    """In a launcher: SIGTERM and SIGHUP (and the end of its own lifeline) act like Ctrl-C, once: the
    job's KeyboardInterrupt path stops the arm and closes the log; repeats are ignored meanwhile, so
    a service manager that signals twice does not cut that shutdown short."""
    fired = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        if fired.is_set():
            return
        fired.set()
        log.warning("%s: stopping the job as on Ctrl-C", signal.Signals(signum).name)
        raise KeyboardInterrupt

    def on_lifeline() -> None:
        if not fired.is_set():
            fired.set()
            _thread.interrupt_main()

    sigs = (signal.SIGTERM, signal.SIGHUP)
    old = {s: signal.signal(s, on_signal) for s in sigs}
    watch(on_lifeline)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
