"""Tenants: `name:key` keys, a keys file of digests, admin keys; each tenant sees only its own
jobs (someone else's id is a 404 like an unknown one), admins see all; per-tenant quota (429);
the dashboard's session cookie with its CSRF double submit.

In process (TestClient) for the details, and against a real `tuner serve` subprocess on SQLite
and PostgreSQL for the acceptance walk."""

from __future__ import annotations

import hashlib
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from starlette.requests import Request

from api import create_app
from api.auth import Keyring, Principal, parse_key_entries, parse_keys_file
from api.settings import Settings
from jobs.connect import open_store
from jobs.store import JobStore
from models.errors import InvalidInput
from tests.api.conftest import TestClient, free_port, gainset_doc, make_settings, run_to_success
from tests.api.test_e2e import clean_env, tuner_command

PROBLEM = "application/problem+json"
KEYS = ["alice:ka-secret", "bob:kb-secret"]
ADMIN = ["ops:kops-secret"]
A, B, OPS = ({"X-API-Key": k} for k in ("ka-secret", "kb-secret", "kops-secret"))
SPEC = {"name": "t", "budget": {"max_simulations": 10}}


def problem(r: Any, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body: dict[str, Any] = r.json()
    assert body["status"] == status
    return body


# ---------------------------------------------------------------- keys


def test_key_entries_and_bare_keys() -> None:
    entries = parse_key_entries(["alice:k1", " bob : k2 ", "lonely"], admin=False, field="K")
    ring = Keyring(entries)
    assert ring.authenticate("k1") == Principal("alice", False)
    assert ring.authenticate("k2") == Principal("bob", False)
    bare = ring.authenticate("lonely")
    assert bare is not None and bare.name == "key-" + hashlib.sha256(b"lonely").hexdigest()[:8]
    assert ring.authenticate("k3") is None and ring.authenticate(None) is None
    with pytest.raises(InvalidInput, match=r"K\.0"):
        parse_key_entries(["alice:"], admin=False, field="K")
    with pytest.raises(InvalidInput, match="tenant name"):
        parse_key_entries(["bad name:k"], admin=False, field="K")
    with pytest.raises(InvalidInput, match="both"):
        Keyring(parse_key_entries(["a:same", "b:same"], admin=False, field="K"))


def test_keys_file_holds_digests_only(tmp_path: Path) -> None:
    path = tmp_path / "keys"
    digest = hashlib.sha256(b"carol-key").hexdigest()
    admin = hashlib.sha256(b"root-key").hexdigest()
    path.write_text(f"# tenants\ncarol {digest}\n\nroot {admin} admin  # operator\n")
    ring = Keyring(parse_keys_file(path))
    assert ring.authenticate("carol-key") == Principal("carol", False)
    assert ring.authenticate("root-key") == Principal("root", True)
    assert ring.authenticate(digest) is None  # the digest itself is no key
    path.write_text("carol nothex\n")
    with pytest.raises(InvalidInput, match="line 1"):
        parse_keys_file(path)


def test_settings_from_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    path = tmp_path / "keys"
    path.write_text(f"dave {hashlib.sha256(b'dk').hexdigest()}\n")
    monkeypatch.setenv("TUNER_API_KEYS", "alice:ka,bob:kb")
    monkeypatch.setenv("TUNER_API_KEYS_FILE", str(path))
    monkeypatch.setenv("TUNER_ADMIN_KEYS", "ops:ko")
    monkeypatch.setenv("TUNER_MAX_ACTIVE_JOBS_PER_TENANT", "3")
    s = Settings()
    assert s.auth_enabled and s.max_active_jobs_per_tenant == 3
    names = {(e.name, e.admin) for e in s.keyring.entries}
    assert names == {("alice", False), ("bob", False), ("dave", False), ("ops", True)}


# ---------------------------------------------------------------- in process


@pytest.fixture
def tenants(store: JobStore) -> Any:
    app = create_app(make_settings(api_keys=KEYS, admin_keys=ADMIN), store=store)
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def test_idempotency_keys_are_per_tenant(tenants: TestClient) -> None:
    h = {"Idempotency-Key": "same"}
    a = tenants.post("/v1/jobs", json=SPEC, headers={**A, **h})
    b = tenants.post("/v1/jobs", json={**SPEC, "name": "other"}, headers={**B, **h})
    assert a.status_code == b.status_code == 202  # no 409, no leak of alice's job
    assert a.json()["id"] != b.json()["id"]
    again = tenants.post("/v1/jobs", json=SPEC, headers={**A, **h})
    assert again.status_code == 200 and again.json()["id"] == a.json()["id"]


def test_jobs_from_before_owners_are_for_admins_only(tenants: TestClient, store: JobStore) -> None:
    old, _ = store.submit({"old": True})  # owner None, as migration 0002 leaves old rows
    problem(tenants.get(f"/v1/jobs/{old.id}", headers=A), 404)
    assert tenants.get(f"/v1/jobs/{old.id}", headers=OPS).status_code == 200
    assert old.id not in [j["id"] for j in tenants.get("/v1/jobs", headers=A).json()["items"]]


def test_the_session_cookie_and_csrf(tenants: TestClient) -> None:
    tenants.cookies.set("tuner_session", "ka-secret")
    r = tenants.get("/v1/jobs")
    assert r.status_code == 200
    body = problem(tenants.post("/v1/jobs", json=SPEC), 403)
    assert "X-CSRF-Token" in body["detail"]
    tenants.cookies.set("tuner_csrf", "tok123")
    problem(tenants.post("/v1/jobs", json=SPEC, headers={"X-CSRF-Token": "other"}), 403)
    r = tenants.post("/v1/jobs", json=SPEC, headers={"X-CSRF-Token": "tok123"})
    assert r.status_code == 202 and r.json()["owner"] == "alice"
    # a header credential needs no CSRF token (it is not sent by a browser on its own)
    tenants.cookies.clear()
    assert tenants.post("/v1/jobs", json=SPEC, headers=B).status_code == 202
    tenants.cookies.set("tuner_session", "wrong")
    problem(tenants.get("/v1/jobs"), 401)


def test_non_api_paths_are_not_refused_and_say_who(store: JobStore) -> None:
    app = create_app(make_settings(api_keys=KEYS, admin_keys=ADMIN), store=store)

    @app.get("/page-test", include_in_schema=False)
    def page(request: Request) -> dict[str, Any]:  # a dashboard-like page
        p = request.state.principal
        return {"who": p and [p.name, p.admin], "authenticated": request.state.authenticated}

    with TestClient(app, raise_server_exceptions=False) as c:
        assert c.get("/page-test").json() == {"who": None, "authenticated": False}
        assert c.get("/page-test", headers=A).json() == {"who": ["alice", False], "authenticated": True}
        c.cookies.set("tuner_session", "kops-secret")
        assert c.get("/page-test").json() == {"who": ["ops", True], "authenticated": True}
        c.cookies.set("tuner_session", "wrong")
        assert c.get("/page-test").json() == {"who": None, "authenticated": False}
    open_app = create_app(make_settings(), store=store)
    open_app.get("/page-test", include_in_schema=False)(page)
    with TestClient(open_app) as c:  # auth off: no principal, everything visible
        assert c.get("/page-test").json() == {"who": None, "authenticated": True}


# ---------------------------------------------------------------- a real `tuner serve`


class Served:
    """`tuner serve --workers 0` on `db_url` with alice, bob and the admin ops."""

    def __init__(self, tmp_path: Path, db_url: str) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = clean_env(tmp_path) | {
            "TUNER_API_KEYS": ",".join(KEYS),
            "TUNER_ADMIN_KEYS": ",".join(ADMIN),
        }
        self.log_path = tmp_path / "serve.log"
        self.log = self.log_path.open("wb")
        cmd = tuner_command() + ["serve", "--port", str(self.port), "--workers", "0",
                                 "--database-url", db_url, "--log-level", "warning"]  # fmt: skip
        self.proc = subprocess.Popen(cmd, env=env, stdout=self.log, stderr=self.log)

    def wait_ready(self, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.log_path.read_text()
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise AssertionError(self.log_path.read_text())

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.log.close()


@pytest.fixture
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A fresh job database of the backend `kind` the test is parametrized with."""
    if request.node.callspec.params["kind"] == "sqlite":
        yield f"sqlite:///{tmp_path / 'tenants.db'}"
        return
    from tests.jobs.conftest import new_pg_database

    with new_pg_database() as url:
        yield url


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("kind", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def test_tenants_against_tuner_serve(kind: str, db_url: str, tmp_path: Path) -> None:
    served = Served(tmp_path, db_url)
    store = open_store(db_url)
    try:
        served.wait_ready()
        http = httpx.Client(base_url=served.url, timeout=60)
        # no key, a wrong key
        problem(http.get("/v1/jobs"), 401)
        problem(http.get("/v1/jobs", headers={"X-API-Key": "nope"}), 401)
        problem(http.get("/v1/jobs", headers={"Authorization": "Bearer nope"}), 401)
        # alice's finished job (with a gain set) and her queued one; bob's queued one
        done = http.post("/v1/jobs", json=SPEC, headers=A).json()
        assert done["owner"] == "alice"
        run_to_success(store, store.get(done["id"]), gainset_doc())
        queued = http.post("/v1/jobs", json=SPEC, headers=A).json()
        bobs = http.post("/v1/jobs", json=SPEC, headers=B).json()
        reads = [f"/v1/jobs/{done['id']}", f"/v1/jobs/{done['id']}/result",
                 f"/v1/jobs/{done['id']}/plot.png", f"/v1/jobs/{done['id']}/events"]  # fmt: skip
        # bob: alice's job is not there, exactly like an unknown id
        unknown = "0" * 32
        for path in reads:
            mine = problem(http.get(path, headers=B), 404)
            ghost = problem(http.get(path.replace(done["id"], unknown), headers=B), 404)
            assert mine["detail"].replace(done["id"], unknown) == ghost["detail"]
        problem(http.post(f"/v1/jobs/{queued['id']}/cancel", headers=B), 404)
        listed = [j["id"] for j in http.get("/v1/jobs", headers=B).json()["items"]]
        assert listed == [bobs["id"]]
        # alice: her own
        for path in reads:
            assert http.get(path, headers=A).status_code == 200, path
        listed = [j["id"] for j in http.get("/v1/jobs", headers=A).json()["items"]]
        assert listed == [queued["id"], done["id"]]
        # the admin: everyone's
        for path in reads:
            assert http.get(path, headers=OPS).status_code == 200, path
        assert http.get(f"/v1/jobs/{bobs['id']}", headers=OPS).status_code == 200
        listed = [j["id"] for j in http.get("/v1/jobs", headers=OPS).json()["items"]]
        assert listed == [bobs["id"], queued["id"], done["id"]]
        cancelled = http.post(f"/v1/jobs/{queued['id']}/cancel", headers=A)
        assert cancelled.status_code == 200 and cancelled.json()["state"] == "cancelled"
        # quota: 20 active jobs of alice, the 21st is 429; bob is not affected
        for _ in range(20):
            assert http.post("/v1/jobs", json=SPEC, headers=A).status_code == 202
        r = http.post("/v1/jobs", json=SPEC, headers=A)
        body = problem(r, 429)
        assert int(r.headers["retry-after"]) > 0 and "20" in body["detail"]
        assert http.post("/v1/jobs", json=SPEC, headers=B).status_code == 202
        # a replay is not a new job: never refused by the quota
        first = http.post("/v1/jobs", json=SPEC, headers={**B, "Idempotency-Key": "k"})
        assert first.status_code == 202
        active = http.get("/v1/jobs?state=queued&limit=200", headers=A).json()["items"]
        assert len(active) == 20
        http.close()
    finally:
        store.close()
        served.close()
