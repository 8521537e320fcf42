"""CLI commands of the service: `serve`, `submit`, `status`, `result`, `demo`.

`register(subparsers)` adds them to the `tuner` command (`tuner/cli.py`); `python -m api` runs
them on their own. Each sets `func(args) -> int`:

    0  success
    1  the server failed or cannot be reached, or the job did not succeed (`--wait`, `demo`)
    2  a client-side error: unreadable spec file, a request the server refused (4xx)

Errors print one line on stderr. The client commands read `--url` (default `$TUNER_URL`, else
http://127.0.0.1:8000) and send `$TUNER_API_KEY` (or `--api-key`) as `X-API-Key`.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from api.client import ApiClient, ClientError, ServerError, default_url
from models.errors import InvalidInput
from models.scenario import read_document

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
DEMO_SPEC = Path("examples") / "quick.yaml"


def _err(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)


def _add_client_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default=None, help="API base URL (default $TUNER_URL or %(default)s)")
    p.add_argument("--api-key", default=None, help="API key (default $TUNER_API_KEY)")


def register(subparsers: Any) -> None:
    """Add the service's subcommands to an argparse subparsers object."""
    p = subparsers.add_parser(
        "serve",
        help="run the HTTP API with embedded job workers",
        description="Run the HTTP API (uvicorn) plus N job-worker processes on the same database. "
        "Ctrl-C / SIGTERM stops accepting requests, drains the workers and exits.",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default %(default)s; 0.0.0.0: every interface)")
    p.add_argument("--port", type=int, default=8000, help="port to listen on (default %(default)s)")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="embedded worker processes (default $TUNER_WORKERS or 1)",
    )
    p.add_argument(
        "--database-url", default=None, help="job database (default $TUNER_DATABASE_URL or SQLite)"
    )
    p.add_argument(
        "--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"],
        help="server log level (default %(default)s)",
    )
    p.set_defaults(func=cmd_serve)

    p = subparsers.add_parser(
        "submit",
        help="submit a tuning job or a calibration (JSON or YAML spec); prints its id",
        description="Submit a tuning job spec to POST /v1/jobs, or a calibration spec (one "
        "with runs and parameters, as `tuner calibrate` reads it) with its run files to POST "
        "/v1/calibrations. `status` and `result` take the id of either.",
    )
    p.add_argument("spec_file", metavar="SPEC_FILE", type=Path,
                   help="tuning job spec, or calibration spec (its run files are uploaded with it)")
    p.add_argument("--wait", action="store_true", help="follow the job's progress until it ends")
    p.add_argument("--idempotency-key", default=None, help="submit at most once under this key")
    _add_client_options(p)
    p.set_defaults(func=cmd_submit)

    p = subparsers.add_parser("status", help="print a job's (or calibration's) status (JSON)")
    p.add_argument("job_id", metavar="ID", help="job or calibration id (as printed by submit)")
    _add_client_options(p)
    p.set_defaults(func=cmd_status)

    p = subparsers.add_parser(
        "result", help="fetch a job's gain set (or a calibration's calibration/v1 result)"
    )
    p.add_argument("job_id", metavar="ID", help="job or calibration id (as printed by submit)")
    p.add_argument("-o", "--output", type=Path, default=None, help="write here (default stdout)")
    _add_client_options(p)
    p.set_defaults(func=cmd_result)

    p = subparsers.add_parser(
        "demo",
        help="serve on a free port with a temporary database, tune examples/quick.yaml, show the gain set",
    )
    p.add_argument("--spec", type=Path, default=None, help=f"job spec (default {DEMO_SPEC})")
    p.add_argument("--timeout", type=float, default=900.0, help="give up after this many seconds")
    p.set_defaults(func=cmd_demo)


# ---------------------------------------------------------------- serve


def cmd_serve(args: argparse.Namespace) -> int:
    from api.server import serve
    from api.settings import Settings

    try:
        settings = Settings()
        settings.keyring  # noqa: B018 - the keys are checked before anything starts
    except ValueError as exc:
        _err(f"bad TUNER_* setting: {exc}")
        return EXIT_USAGE
    except InvalidInput as exc:
        _err(str(exc))
        return EXIT_USAGE
    workers = settings.workers if args.workers is None else args.workers
    if workers < 0:
        _err("--workers must be >= 0")
        return EXIT_USAGE
    return serve(
        settings,
        host=args.host,
        port=args.port,
        workers=workers,
        database_url=args.database_url,
        log_level=args.log_level,
    )


# ---------------------------------------------------------------- client commands


def _read_spec(path: Path) -> dict[str, Any]:
    doc = read_document(path)
    if not isinstance(doc, dict):
        raise InvalidInput(str(path), "a job spec must be a JSON/YAML object")
    return doc


def _client(args: argparse.Namespace) -> ApiClient:
    return ApiClient(args.url or default_url(), api_key=args.api_key)


def is_calibration(spec: dict[str, Any]) -> bool:
    """A calibration spec names runs and parameters (a tuning job spec has neither field)."""
    return "runs" in spec and "parameters" in spec


def calibration_upload(path: Path) -> tuple[dict[str, Any], dict[str, str]]:
    """(spec, {run name: CSV text}) of a calibration spec file, as the server takes them: run
    files read relative to the spec's folder, a `base` scenario file inlined (the service reads
    no files)."""
    from models.scenario import PRESET_NAMES
    from tuner.calibrate import SCHEMA, read_spec_file

    doc, texts, folder = read_spec_file(path)
    base = doc.get("base")
    if isinstance(base, str) and base not in PRESET_NAMES:
        file = Path(base) if Path(base).is_absolute() else folder / base
        if not file.exists():
            raise InvalidInput("base", f"neither a preset ({', '.join(PRESET_NAMES)}) nor a file: {base}")
        scenario = read_document(file)
        if isinstance(scenario, dict) and scenario.get("schema") == SCHEMA:
            scenario = scenario.get("scenario")
        doc = {**doc, "base": scenario}
    return doc, texts


def progress_line(status: dict[str, Any]) -> str:
    progress = status.get("progress") or {}
    if "evaluations" in progress:  # a calibration
        parts = [f"calibration {status.get('id')}: {status.get('state')}",
                 f"evaluations={progress.get('evaluations')}"]  # fmt: skip
        best = progress.get("best_weighted_rms")
        if isinstance(best, int | float):
            parts.append(f"best_weighted_rms={best:.5g}")
        if progress.get("phase"):
            parts.append(str(progress["phase"]))
        parts.append(f"attempt {status.get('attempts')}/{status.get('max_attempts')}")
        if status.get("error"):
            parts.append(f"error: {status['error']}")
        return "  ".join(parts)
    parts = [f"job {status.get('id')}: {status.get('state')}"]
    sims = progress.get("simulations")
    if sims is not None:
        budget = progress.get("budget_simulations")
        parts.append(f"simulations={sims}" + (f"/{budget}" if isinstance(budget, int) else ""))
    best = progress.get("best_objective")
    if isinstance(best, int | float):
        parts.append(f"best_objective={best:.5g}")
    parts.append(f"attempt {status.get('attempts')}/{status.get('max_attempts')}")
    if status.get("error"):
        parts.append(f"error: {status['error']}")
    return "  ".join(parts)


def _follow(client: ApiClient, job_id: str, collection: str = "jobs") -> dict[str, Any]:
    """Print a progress line per `progress` event; return the final status."""
    final: dict[str, Any] = {}
    for event in client.events(job_id, collection=collection):
        if not isinstance(event.data, dict):
            continue
        if event.event == "progress":
            print(progress_line(event.data), file=sys.stderr, flush=True)
        elif event.event == "done":
            final = event.data
    return final


def _run_client(func: Any) -> int:
    try:
        result: int = func()
        return result
    except (InvalidInput, ClientError) as exc:
        _err(str(exc))
        return EXIT_USAGE
    except ServerError as exc:
        _err(str(exc))
        return EXIT_FAILED


def cmd_submit(args: argparse.Namespace) -> int:
    def run() -> int:
        spec = _read_spec(args.spec_file)
        calibration = is_calibration(spec)
        with _client(args) as client:
            if calibration:
                doc, runs = calibration_upload(args.spec_file)
                status = client.submit_calibration(doc, runs, idempotency_key=args.idempotency_key)
            else:
                status = client.submit(spec, idempotency_key=args.idempotency_key)
            print(status["id"], flush=True)
            if not args.wait:
                return EXIT_OK
            final = _follow(client, status["id"], "calibrations" if calibration else "jobs")
        state = final.get("state")
        what = "calibration" if calibration else "job"
        print(f"{what} {status['id']} {state}", file=sys.stderr)
        return EXIT_OK if state == "succeeded" else EXIT_FAILED

    return _run_client(run)


def cmd_status(args: argparse.Namespace) -> int:
    def run() -> int:
        with _client(args) as client:
            print(json.dumps(client.status(args.job_id), indent=2))
        return EXIT_OK

    return _run_client(run)


def cmd_result(args: argparse.Namespace) -> int:
    def run() -> int:
        with _client(args) as client:
            gainset = client.result(args.job_id)
        text = json.dumps(gainset, indent=2) + "\n"
        if args.output is None:
            sys.stdout.write(text)
            return EXIT_OK
        try:
            args.output.write_text(text)
        except OSError as exc:
            raise InvalidInput(str(args.output), f"cannot write: {exc.strerror}") from None
        print(f"wrote {args.output}", file=sys.stderr)
        return EXIT_OK

    return _run_client(run)


# ---------------------------------------------------------------- demo


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


def _demo_spec(path: Path | None) -> Path:
    if path is not None:
        return path
    for candidate in (Path.cwd() / DEMO_SPEC, Path(__file__).resolve().parent.parent / DEMO_SPEC):
        if candidate.exists():
            return candidate
    return Path.cwd() / DEMO_SPEC


def serve_subprocess(
    port: int,
    database_url: str,
    *,
    workers: int = 1,
    log_level: str = "warning",
    env: dict[str, str] | None = None,
) -> subprocess.Popen[bytes]:
    """`python -m api serve` on 127.0.0.1:`port` (used by `demo` and the end-to-end test)."""
    cmd = [
        sys.executable,
        "-m",
        "api",
        "serve",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--workers",
        str(workers),
        "--database-url",
        database_url,
        "--log-level",
        log_level,
    ]
    return subprocess.Popen(cmd, env=env)


def stop_subprocess(proc: subprocess.Popen[bytes], timeout: float = 90.0) -> int:
    """SIGTERM (a clean, draining shutdown), then SIGKILL after `timeout`."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def _summary(gainset: dict[str, Any]) -> str:
    lines = [f"controller: {gainset.get('controller')}"]
    gains = gainset.get("gains") or {}
    lines.append("gains: " + ", ".join(f"{k}={v:.6g}" for k, v in gains.items()))
    cert = gainset.get("certificate") or {}
    lines.append(
        f"certificate: admissible={cert.get('admissible')} q_min_eig={cert.get('q_min_eig')}"
    )
    for name, m in (gainset.get("metrics") or {}).items():
        if isinstance(m, dict):
            lines.append(
                f"  {name}: rmse_deg={m.get('rmse_deg')} max_deg={m.get('max_deg')} "
                f"final_err_deg={m.get('final_err_deg')} u_tv={m.get('u_tv')}"
            )
    return "\n".join(lines)


def cmd_demo(args: argparse.Namespace) -> int:
    spec_path = _demo_spec(args.spec)
    try:
        spec = _read_spec(spec_path)
    except InvalidInput as exc:
        _err(str(exc))
        return EXIT_USAGE
    env = {k: v for k, v in os.environ.items() if k not in ("TUNER_API_KEYS", "TUNER_DATABASE_URL")}
    with tempfile.TemporaryDirectory(prefix="tuner-demo-") as tmp:
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        database_url = f"sqlite:///{Path(tmp) / 'demo.db'}"
        print(f"demo: serving on {url} (database {database_url})", file=sys.stderr, flush=True)
        proc = serve_subprocess(port, database_url, env=env)
        started = time.monotonic()
        try:
            with ApiClient(url, api_key="") as client:
                client.wait_healthy(timeout=60.0, alive=lambda: proc.poll() is None)
                status = client.submit(spec)
                job_id = status["id"]
                print(
                    f"demo: submitted {spec_path.name} as job {job_id}", file=sys.stderr, flush=True
                )
                final: dict[str, Any] = {}
                for event in client.events(job_id):
                    if not isinstance(event.data, dict):
                        continue
                    elapsed = time.monotonic() - started
                    if event.event == "progress":
                        print(f"[{elapsed:6.1f}s] {progress_line(event.data)}", flush=True)
                    elif event.event == "done":
                        final = event.data
                    if elapsed > args.timeout:
                        client.cancel(job_id)
                        _err(f"demo timed out after {args.timeout:.0f} s; job cancelled")
                        return EXIT_FAILED
                if final.get("state") != "succeeded":
                    _err(f"job {job_id} ended {final.get('state')}: {final.get('error')}")
                    return EXIT_FAILED
                gainset = client.result(job_id)
            print(json.dumps(gainset, indent=2))
            print(_summary(gainset), file=sys.stderr)
            return EXIT_OK
        except ClientError as exc:
            _err(str(exc))
            return EXIT_USAGE
        except ServerError as exc:
            _err(str(exc))
            return EXIT_FAILED
        finally:
            code = stop_subprocess(proc)
            print(f"demo: server stopped (exit {code})", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m api", description="barrel-tuner service")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(argv)
    code: int = args.func(args)
    return code
