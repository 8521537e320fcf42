"""One embedded job-worker process of `tuner serve` (`python -m api._worker`).

It is `jobs.worker.run_worker_process` (lease, heartbeat and poll times from the `TUNER_*`
worker settings) with two differences that suit a child of `serve`:

- SIGINT is ignored: a terminal's Ctrl-C reaches the whole process group, but only `serve`
  acts on it; it then sends SIGTERM, which the worker turns into a drain (stop claiming, stop
  the running job and requeue it unless it finishes first);
- the worker drains itself when its parent is gone (`serve` killed without a chance to stop it);
- it lowers its own CPU priority by `TUNER_WORKER_NICE` (default 10, 0 = as the server): a
  tuning job is batch work, and on a machine it shares with the HTTP server it must not take the
  cores that keep status and event requests fast. On an otherwise idle machine the niceness costs
  the job nothing; only when the two compete does the server go first.

The database URL comes in `TUNER_DATABASE_URL` (not argv, so a password never shows in `ps`).
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from typing import Annotated

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class WorkerProcessSettings(BaseSettings):
    """What only an embedded worker process reads (`TUNER_WORKER_NICE`)."""

    model_config = SettingsConfigDict(env_prefix="TUNER_", extra="ignore")

    worker_nice: Annotated[int, Field(ge=0, le=19)] = 10  # niceness added to the worker process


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
    nice = WorkerProcessSettings().worker_nice
    if nice:
        os.nice(nice)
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
