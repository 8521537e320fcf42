"""One embedded job-worker process of `tuner serve` (`python -m api._worker`).

It is `jobs.worker.run_worker_process` (lease, heartbeat and poll times from the `TUNER_*`
worker settings) with two differences that suit a child of `serve`:

- SIGINT is ignored: a terminal's Ctrl-C reaches the whole process group, but only `serve`
  acts on it; it then sends SIGTERM, which the worker turns into a drain (stop claiming, stop
  the running job and requeue it unless it finishes first);
- the worker drains itself when its parent is gone (`serve` killed without a chance to stop it).

The database URL comes in `TUNER_DATABASE_URL` (not argv, so a password never shows in `ps`).
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(1.0)
        if os.getppid() != parent:
            logging.getLogger("api.worker").warning("serve process gone; draining")
            os.kill(os.getpid(), signal.SIGTERM)
            return


def main() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(
        level=os.environ.get("TUNER_LOG_LEVEL", "info").upper(),
        format="%(asctime)s %(levelname)s %(name)s[%(process)d]: %(message)s",
    )
    from jobs.settings import load_settings
    from jobs.worker import WorkerOptions, run_worker_process

    settings = load_settings()
    opts = WorkerOptions(
        database_url=settings.resolved_database_url(),
        lease_s=settings.lease_seconds,
        heartbeat_s=settings.heartbeat_seconds,
        poll_s=settings.poll_seconds,
    )
    threading.Thread(target=_watch_parent, args=(os.getppid(),), daemon=True).start()
    return run_worker_process(opts, handle_signals=(signal.SIGTERM,))


if __name__ == "__main__":
    sys.exit(main())
