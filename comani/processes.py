"""Process helpers shared by the run directories (evaluation runs, generation parts) and the
worker pools (evaluation, ``comani dataset add-obs``)."""

from __future__ import annotations

import os
import threading
import time

#: How often a pool process checks that the process that started it is still alive.
PARENT_POLL_S = 1.0


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists (a lock held by a dead process is stale)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, but someone else's
        return True
    return True


def exit_with_parent(parent_pid: int) -> None:
    """Pool initializer: end this worker process when its parent dies.

    ``kill -9`` of the parent alone (not its process group) would otherwise leave every pool
    worker blocked on its task queue for ever, holding its env (about 1 GB each); the rerun
    that resumes the work would start N more.
    """

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="comani-parent-watch", daemon=True).start()
