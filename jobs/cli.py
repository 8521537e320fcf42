"""The ``worker`` CLI command: ``tuner worker [--concurrency N] [--once] ...``.

The top-level CLI (`tuner.cli`) calls `register(subparsers)`; then ``args.func(args)`` returns
the exit code (0: drained/finished cleanly, 1: store unavailable or a worker process failed,
2: invalid arguments). ``python -m jobs.cli worker ...`` runs the command without `tuner.cli`.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
from collections.abc import Sequence
from typing import Any

from jobs.errors import StoreUnavailable
from jobs.settings import load_settings, normalize_url
from jobs.worker import (
    CALIBRATION_RUNNER,
    DEFAULT_RUNNER,
    WorkerOptions,
    prepare_optuna_storage,
    run_worker_process,
)
from jobs.worker import run_workers as _run_workers
from models.errors import InvalidInput

log = logging.getLogger(__name__)


def _positive(kind: type[int] | type[float]) -> Any:
    def parse(text: str) -> int | float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"must be > 0: {text!r}")
        return value

    return parse


def register(subparsers: Any) -> None:
    """Add the ``worker`` subcommand to an argparse subparsers object."""
    p = subparsers.add_parser(
        "worker",
        help="run job-queue workers",
        description="Lease tuning jobs from the job database and run them. SIGTERM/SIGINT "
        "drain: stop claiming, stop the running job and requeue it (a second signal: at once).",
    )
    p.add_argument(
        "--database-url",
        help="SQLAlchemy URL of the job database (default: $TUNER_DATABASE_URL, else the "
        "SQLite file $XDG_DATA_HOME/barrel-tuner/jobs.db)",
    )
    p.add_argument(
        "--concurrency",
        type=_positive(int),
        metavar="N",
        help="worker processes (default: $TUNER_WORKER_CONCURRENCY or 1)",
    )
    p.add_argument(
        "--lease-seconds",
        type=_positive(float),
        metavar="S",
        help="job lease; a worker silent for this long loses its job (default 30)",
    )
    p.add_argument(
        "--heartbeat-seconds",
        type=_positive(float),
        metavar="S",
        help="lease renewal and progress interval (default 1)",
    )
    p.add_argument(
        "--poll-seconds",
        type=_positive(float),
        metavar="S",
        help="wait between claims when the queue is empty (default 0.5)",
    )
    p.add_argument(
        "--dask",
        metavar="ADDRESS",
        help="run each leased job's simulations on this Dask scheduler (tcp://HOST:PORT; "
        "default: $TUNER_DASK_ADDRESS, else on this machine)",
    )
    p.add_argument("--once", action="store_true", help="run at most one job per process, then exit")
    p.add_argument(
        "--runner",
        default=DEFAULT_RUNNER,
        metavar="MODULE:FUNCTION",
        help=f"job runner (default {DEFAULT_RUNNER})",
    )
    p.add_argument(
        "--calibration-runner",
        default=CALIBRATION_RUNNER,
        metavar="MODULE:FUNCTION",
        help=f"runner of calibration jobs (default {CALIBRATION_RUNNER})",
    )
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(func=run_worker_command)


def run_worker_command(args: argparse.Namespace) -> int:
    """The ``worker`` command; returns the exit code."""
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s[%(process)d]: %(message)s"
    )
    logging.getLogger("alembic").setLevel(logging.WARNING)  # one line per migration step
    try:
        settings = load_settings()
        url = args.database_url and normalize_url(args.database_url)
        opts = WorkerOptions(
            database_url=url or settings.resolved_database_url(),
            runner=args.runner,
            calibration_runner=args.calibration_runner,
            lease_s=args.lease_seconds or settings.lease_seconds,
            heartbeat_s=args.heartbeat_seconds or settings.heartbeat_seconds,
            poll_s=args.poll_seconds or settings.poll_seconds,
            once=args.once,
            dask_address=args.dask or settings.dask_address,
        )
        if args.child:  # one process of --concurrency N: the parent forwards SIGINT as SIGTERM
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            return run_worker_process(opts, handle_signals=(signal.SIGTERM,), watch_parent=True)
        if opts.heartbeat_s >= opts.lease_s:
            raise InvalidInput("--heartbeat-seconds", "must be shorter than --lease-seconds")
        from jobs.connect import open_store

        open_store(opts.database_url).close()  # fail early on a bad URL; migrate once
        try:
            prepare_optuna_storage(opts.database_url)
        except Exception as e:  # the runner creates the tables itself if need be
            log.warning("could not prepare Optuna's tables: %s", e)
        return _run_workers(opts, args.concurrency or settings.worker_concurrency)
    except InvalidInput as e:
        print(f"tuner worker: error: {e}", file=sys.stderr)
        return 2
    except StoreUnavailable as e:
        print(f"tuner worker: error: {e}", file=sys.stderr)
        return 1


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m jobs.cli worker ...``."""
    parser = argparse.ArgumentParser(prog="python -m jobs.cli")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
