"""Child processes that do not outlive their parent (Linux ``PR_SET_PDEATHSIG``).

Both halves start long-lived children: ``dtpro serve --workers N`` its server workers
(serving/workers.py), ``dtpro sweep`` its training runs (training/lab/trial.py). Killed parents (even by
SIGKILL) must not leave those running unseen, and this is the one place that asks the kernel for it;
it lives below both halves because serving may not import training.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def parent_death_signal(sig: int = signal.SIGTERM) -> Callable[[], None] | None:
    """A function that, called in a process, has the kernel send that process ``sig`` when its parent
    dies; None where there is no ``prctl`` (not Linux).

    libc is looked up here, when this is called, so the function it returns only makes the one call:
    it is safe as a ``preexec_fn`` of a child forked from a threaded process (no import and no lock
    between fork and exec). The "parent" is the thread that forked the child, not the process.
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    signum = int(sig)
    return lambda: prctl(PR_SET_PDEATHSIG, signum)
