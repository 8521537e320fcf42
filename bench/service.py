"""Benchmark of the job service, one run, bounded in count and time, loopback only.

1. Job claim throughput (claim + complete, the queue's own work) on SQLite and PostgreSQL, with
   1 and 4 claiming processes.
2. Status-poll latency: `tuner serve` on a free loopback port (SQLite, no workers), 100
   concurrent clients polling `GET /v1/jobs/{id}`, 20 requests each; p50 / p99.
4. Status under load (`--status`, also run by default): `wrk -t1 -c100` (Debian's package)
   against `/healthz` and `GET /v1/jobs/{id}` of one `tuner serve` (SQLite, one embedded
   worker), idle and while that worker runs a tuning job; throughputs, p50/p99 and the ratio
   status/healthz, the two endpoints measured alternately in the same run; once per HTTP event
   loop (`TUNER_HTTP_LOOP`: asyncio, the default, and uvloop, the default before).
3. Queue overhead: the default tuning job (`{}`) run directly, and the same job through the
   service (submit over HTTP, a worker, Optuna trials in the RDB storage, result fetched):
   (service wall - direct wall) / direct wall.

Run: `.venv/bin/python -m bench.service [--jobs 400]` (PostgreSQL at 127.0.0.1:5432, trust auth);
`.venv/bin/python -m bench.service --status` runs part 4 alone.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

PG_ADMIN = os.environ.get("TUNER_TEST_PG_DSN", "host=127.0.0.1 port=5432 user=postgres dbname=test")


@contextmanager
def pg_database() -> Iterator[str]:
    import psycopg

    admin = psycopg.connect(PG_ADMIN, autocommit=True, connect_timeout=5)
    name = f"bench_{uuid.uuid4().hex[:10]}"
    admin.execute(f'CREATE DATABASE "{name}"')
    try:
        yield f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    finally:
        admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.close()


def _claimer(url: str, out: multiprocessing.Queue) -> None:
    from jobs.connect import open_store

    store = open_store(url, migrate=False)
    n = 0
    worker = f"bench-{os.getpid()}"
    while (job := store.claim(worker, lease_s=30)) is not None:
        assert job.lease_token is not None
        store.complete(job.id, job.lease_token, {"ok": True})
        n += 1
    store.close()
    out.put(n)


def claim_throughput(url: str, jobs: int, procs: int) -> float:
    from jobs.connect import open_store

    store = open_store(url)
    for i in range(jobs):
        store.submit({"bench": i})
    store.close()
    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    ps = [ctx.Process(target=_claimer, args=(url, q)) for _ in range(procs)]
    t0 = time.perf_counter()
    for p in ps:
        p.start()
    done = sum(q.get(timeout=300) for _ in ps)
    dt = time.perf_counter() - t0
    for p in ps:
        p.join(timeout=30)
    assert done == jobs, (done, jobs)
    return jobs / dt


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def server(db: Path, workers: int, **env_extra: str) -> Iterator[str]:
    port = free_port()
    env = os.environ | {"TUNER_DATABASE_URL": f"sqlite:///{db}", **env_extra}
    proc = subprocess.Popen(
        [sys.executable, "-m", "tuner.cli", "serve", "--port", str(port), "--workers", str(workers)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        else:
            raise RuntimeError("server did not become ready")
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=60)


async def poll_latency(url: str, job_id: str, clients: int, per_client: int) -> list[float]:
    lat: list[float] = []

    async def client(c: httpx.AsyncClient) -> None:
        for _ in range(per_client):
            t0 = time.perf_counter()
            r = await c.get(f"{url}/v1/jobs/{job_id}")
            lat.append(time.perf_counter() - t0)
            assert r.status_code == 200

    limits = httpx.Limits(max_connections=clients)
    async with httpx.AsyncClient(limits=limits, timeout=30) as c:
        await asyncio.wait_for(asyncio.gather(*[client(c) for _ in range(clients)]), timeout=120)
    return lat


_UNITS = {"us": 1e-3, "ms": 1.0, "s": 1e3, "m": 60e3}


def wrk(url: str, seconds: float, connections: int = 100, threads: int = 1) -> tuple[float, float, float]:
    """(requests/s, p50, p99 latency in ms) of `wrk -t<threads> -c<connections>`; fails on errors.
    One wrk thread by default: it drives >10k req/s here, and leaves the server the other core."""
    exe = shutil.which("wrk") or "/usr/bin/wrk"
    out = subprocess.run(
        [exe, f"-t{threads}", f"-c{connections}", f"-d{seconds:g}s", "--latency", "--timeout", "10s", url],
        capture_output=True, text=True, check=True, timeout=seconds + 60,
    ).stdout
    rps = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))  # type: ignore[union-attr]
    if "Non-2xx or 3xx responses" in out or "Socket errors" in out:
        raise RuntimeError(f"wrk saw errors on {url}:\n{out}")
    ms = []
    for q in ("50", "99"):
        m = re.search(rf"^\s+{q}%\s+([\d.]+)(us|ms|s|m)\s*$", out, re.M)
        assert m is not None, out
        ms.append(float(m.group(1)) * _UNITS[m.group(2)])
    return rps, ms[0], ms[1]


def status_under_load(seconds: float, rounds: int, loops: tuple[str, ...]) -> None:
    """Part 4: /healthz vs GET /v1/jobs/{id}, idle and with a job running, per event loop."""
    print(f"4. status under load: wrk -t1 -c100, {rounds} x {seconds:g} s per endpoint, alternating")
    print("   loop    | condition    | /healthz req/s | p50 ms | p99 ms | status req/s | p50 ms | p99 ms | ratio")
    for loop in loops:
        with tempfile.TemporaryDirectory() as tmp, server(
            Path(tmp) / "load.db", workers=1, TUNER_HTTP_LOOP=loop
        ) as url:
            _status_rows(url, loop, seconds, rounds)
    print("   (targets: ratio >= 0.6, status p99 <= 150 ms; p50 is the rounds' mean, p99 the worst round's;")
    print("    the server's own log level stays at its default, info, access log included)")


def _status_rows(url: str, loop: str, seconds: float, rounds: int) -> None:
    long_job = {"name": "bench-load", "budget": {"max_simulations": 100000, "max_wall_s": 600}}
    for condition in ("idle", "job running"):
        if condition == "idle":
            spec = {"budget": {"max_simulations": 10}}
            job = httpx.post(f"{url}/v1/jobs", json=spec, timeout=30).json()
            deadline = time.monotonic() + 120
            while httpx.get(f"{url}/v1/jobs/{job['id']}", timeout=30).json()["state"] not in (
                "succeeded", "failed"
            ) and time.monotonic() < deadline:
                time.sleep(0.2)
        else:
            job = httpx.post(f"{url}/v1/jobs", json=long_job, timeout=30).json()
            deadline = time.monotonic() + 120
            while (st := httpx.get(f"{url}/v1/jobs/{job['id']}", timeout=30).json())[
                "progress"
            ]["simulations"] == 0 and time.monotonic() < deadline:
                time.sleep(0.2)
            assert st["state"] == "running", st
        health, status = [], []
        for _ in range(rounds):
            health.append(wrk(f"{url}/healthz", seconds))
            status.append(wrk(f"{url}/v1/jobs/{job['id']}", seconds))
        h_rps, s_rps = (sum(r[0] for r in runs) / rounds for runs in (health, status))
        h_p50, s_p50 = (sum(r[1] for r in runs) / rounds for runs in (health, status))
        h_p99, s_p99 = (max(r[2] for r in runs) for runs in (health, status))
        print(f"   {loop:<7} | {condition:<12} | {h_rps:14.0f} | {h_p50:6.1f} | {h_p99:6.1f} | "
              f"{s_rps:12.0f} | {s_p50:6.1f} | {s_p99:6.1f} | {s_rps / h_rps:5.2f}")
        if condition == "job running":
            st = httpx.get(f"{url}/v1/jobs/{job['id']}", timeout=30).json()
            assert st["state"] == "running", f"the job ended during the measurement: {st}"
            httpx.post(f"{url}/v1/jobs/{job['id']}/cancel", timeout=30)


def pct(xs: list[float], q: float) -> float:
    return sorted(xs)[min(len(xs) - 1, int(q * len(xs)))]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs", type=int, default=400)
    ap.add_argument("--clients", type=int, default=100)
    ap.add_argument("--per-client", type=int, default=20)
    ap.add_argument("--status", action="store_true", help="only part 4 (status under load)")
    ap.add_argument("--seconds", type=float, default=5.0, help="part 4: seconds per wrk run")
    ap.add_argument("--rounds", type=int, default=2, help="part 4: wrk runs per endpoint")
    ap.add_argument(
        "--loops", default="asyncio,uvloop",
        help="part 4: TUNER_HTTP_LOOP values to compare (asyncio is the default; uvloop was, before)",
    )  # fmt: skip
    args = ap.parse_args()
    if args.status:
        status_under_load(args.seconds, args.rounds, tuple(args.loops.split(",")))
        return

    print("1. job claim throughput (claim + complete), jobs/s")
    with tempfile.TemporaryDirectory() as tmp:
        for procs in (1, 4):
            url = f"sqlite:///{tmp}/claims{procs}.db"
            print(f"   SQLite     {procs} process(es): {claim_throughput(url, args.jobs, procs):8.0f}")
    for procs in (1, 4):
        with pg_database() as url:
            print(f"   PostgreSQL {procs} process(es): {claim_throughput(url, args.jobs, procs):8.0f}")

    with tempfile.TemporaryDirectory() as tmp:
        with server(Path(tmp) / "poll.db", workers=0) as url:
            job = httpx.post(f"{url}/v1/jobs", json={"budget": {"max_simulations": 10}}, timeout=30).json()
            lat = asyncio.run(poll_latency(url, job["id"], args.clients, args.per_client))
        print(f"2. status poll, {args.clients} concurrent clients x {args.per_client}: "
              f"p50 {pct(lat, 0.5) * 1e3:.1f} ms, p99 {pct(lat, 0.99) * 1e3:.1f} ms, "
              f"{len(lat) / sum(lat) * args.clients:.0f} req/s")

        from tuner.jobspec import parse_job
        from tuner.tune import run_tuning

        t0 = time.perf_counter()
        direct = run_tuning(parse_job({}))
        t_direct = time.perf_counter() - t0
        with server(Path(tmp) / "jobs.db", workers=1) as url:
            walls = []
            for _ in range(2):  # the first job also pays the worker's start (imports, model build)
                t0 = time.perf_counter()
                job = httpx.post(f"{url}/v1/jobs", json={}, timeout=30).json()
                deadline = time.monotonic() + 600
                while time.monotonic() < deadline:
                    st = httpx.get(f"{url}/v1/jobs/{job['id']}", timeout=30).json()
                    if st["state"] in ("succeeded", "failed", "cancelled"):
                        break
                    time.sleep(0.2)
                assert st["state"] == "succeeded", st
                result = httpx.get(f"{url}/v1/jobs/{job['id']}/result", timeout=30).json()
                walls.append(time.perf_counter() - t0)
        same = result["gains"] == direct["gains"]
        for label, t in zip(("first job (cold worker)", "second job (warm worker)"), walls, strict=True):
            print(f"3. default tuning job, {label}: direct {t_direct:.1f} s, through the service {t:.1f} s "
                  f"-> queue overhead {(t - t_direct) / t_direct * 100:.1f} % of the job's compute")
        print(f"   same gains as the direct run: {same}")
    status_under_load(args.seconds, args.rounds, tuple(args.loops.split(",")))


if __name__ == "__main__":
    main()
