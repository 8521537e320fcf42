"""The client commands against the app under a real uvicorn on loopback (real SQLite store)."""

from __future__ import annotations

import argparse
import json

import pytest

from api import create_app
from api.cli import main, progress_line, register
from api.client import parse_sse
from tests.api.conftest import LiveServer, make_settings, run_to_success, seed_job


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_register_adds_the_commands():
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    for argv in (["serve", "--port", "9000", "--workers", "2"], ["submit", "x.yaml", "--wait"],
                 ["status", "abc"], ["result", "abc", "-o", "out.json"], ["demo"]):  # fmt: skip
        args = parser.parse_args(argv)
        assert callable(args.func)
    args = parser.parse_args(["serve"])
    assert (args.host, args.port, args.workers, args.database_url) == (
        "127.0.0.1",
        8000,
        None,
        None,
    )


def test_status(capsys, live, store):
    job = seed_job(store)
    code, out, err = run(capsys, "status", job.id, "--url", live.url)
    assert code == 0, err
    assert json.loads(out)["id"] == job.id


def test_status_unknown_job_is_a_client_error(capsys, live):
    code, out, err = run(capsys, "status", "nope", "--url", live.url)
    assert code == 2
    assert out == ""
    assert len(err.strip().splitlines()) == 1
    assert "404" in err and "nope" in err


def test_result_not_ready_then_written(capsys, live, store, tmp_path):
    job = seed_job(store)
    code, _, err = run(capsys, "result", job.id, "-o", str(tmp_path / "g.json"), "--url", live.url)
    assert code == 2 and "409" in err and len(err.strip().splitlines()) == 1
    run_to_success(store, job)
    code, _, err = run(capsys, "result", job.id, "-o", str(tmp_path / "g.json"), "--url", live.url)
    assert code == 0, err
    assert json.loads((tmp_path / "g.json").read_text())["schema"] == "gainset/v1"
    code, out, _ = run(capsys, "result", job.id, "--url", live.url)
    assert code == 0 and json.loads(out)["controller"] == "absmc"


def test_submit_unreadable_files(capsys, live, tmp_path):
    code, _, err = run(capsys, "submit", str(tmp_path / "missing.yaml"), "--url", live.url)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "missing.yaml" in err
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    code, _, err = run(capsys, "submit", str(bad), "--url", live.url)
    assert code == 2 and len(err.strip().splitlines()) == 1
    listy = tmp_path / "list.json"
    listy.write_text("[1, 2]")
    code, _, err = run(capsys, "submit", str(listy), "--url", live.url)
    assert code == 2 and "object" in err


def test_unreachable_server_is_exit_1(capsys):
    from tests.api.conftest import free_port

    code, _, err = run(capsys, "status", "abc", "--url", f"http://127.0.0.1:{free_port()}")
    assert code == 1 and "cannot reach" in err


def test_api_key_from_the_environment(capsys, store, monkeypatch):
    with LiveServer(create_app(make_settings(api_keys=["me:s3cret"]), store=store)) as server:
        job, _ = store.submit({"seeded": True}, owner="me")
        monkeypatch.delenv("TUNER_API_KEY", raising=False)
        code, _, err = run(capsys, "status", job.id, "--url", server.url)
        assert code == 2 and "401" in err
        monkeypatch.setenv("TUNER_API_KEY", "s3cret")
        code, _, err = run(capsys, "status", job.id, "--url", server.url)
        assert code == 0, err
        code, _, err = run(capsys, "status", job.id, "--url", server.url, "--api-key", "wrong")
        assert code == 2 and "invalid API key" in err


def test_events_over_real_http(live, store):
    from api.client import ApiClient

    job = seed_job(store)
    run_to_success(store, job)
    with ApiClient(live.url, api_key="") as client:
        events = list(client.events(job.id))
    assert [e.event for e in events] == ["progress", "done"]
    assert "succeeded" in progress_line(events[-1].data)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('event: progress\ndata: {"a": 1}\nid: 3\n\n', [("progress", {"a": 1}, "3")]),
        (": ping\n\nevent: done\ndata: {}\n\n", [("done", {}, None)]),
        ("data: line1\ndata: line2\n\n", [("message", "line1\nline2", None)]),
        ("event: x\n", []),  # no blank line: not dispatched
    ],
)
def test_parse_sse(text, expected):
    got = [(e.event, e.data, e.id) for e in parse_sse(iter(text.split("\n")))]
    assert got == expected
