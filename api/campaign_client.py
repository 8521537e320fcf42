"""`tuner campaign --url URL DIR`: one campaign round through a server, on the same folder as
the local command, with the same exit codes (0 gains safe, 1 no gains it calls safe or the
server failed, 2 bad input: one line naming it).

The folder stays the record: the campaign is created on the server the first time (its id kept
in DIR/.campaign-server.json by server URL), the runs in DIR/runs the server lacks are uploaded
(runs the server has and the folder lacks are downloaded into DIR/runs), the server's finished
rounds the folder lacks are written as DIR/rounds/N/, then a round is started (or the one
running is followed), its progress printed on stderr, and it is written as DIR/rounds/N/ with
the gains to `-o` when safe — what `tuner campaign DIR` writes locally.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Any

from api.client import ApiClient, ClientError, ServerError, default_url
from models.errors import InvalidInput

STATE_FILE = ".campaign-server.json"
EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def local_spec(directory: Path) -> tuple[dict[str, Any], dict[str, str], int]:
    """(the campaign as the server takes it, {run name: CSV text}, rounds in the folder), checked
    as `tuner campaign` checks the folder (`InvalidInput` naming the file, row and column). A
    `base` scenario file is sent inline (the server reads no files)."""
    from jobs.campaign import check_campaign
    from models.scenario import PRESET_NAMES, read_document
    from tuner.campaign import SPEC_FILE, load_campaign

    campaign = load_campaign(directory)  # every check of the local command, runs included
    doc = dict(read_document(directory / SPEC_FILE))
    base = doc.get("base")
    if isinstance(base, str) and base not in PRESET_NAMES:
        path = Path(base) if Path(base).is_absolute() else directory / base
        doc["base"] = read_document(path)
    try:
        spec = check_campaign(doc)
    except InvalidInput as exc:
        raise InvalidInput(f"{directory / SPEC_FILE}: {exc.field}", exc.message) from None
    return spec, dict(campaign.texts), len(campaign.rounds)


def _state(directory: Path) -> dict[str, Any]:
    f = directory / STATE_FILE
    if not f.is_file():
        return {}
    try:
        doc = json.loads(f.read_text())
    except (OSError, ValueError) as exc:
        raise InvalidInput(str(f), f"unreadable ({exc}): remove it to start a new campaign on the server") from None
    return doc if isinstance(doc, dict) else {}


def _remember(directory: Path, url: str, campaign_id: str) -> None:
    state = _state(directory)
    state[url] = {"campaign_id": campaign_id}
    tmp = directory / f".{STATE_FILE}.tmp"
    tmp.write_text(json.dumps(state, indent=2) + "\n")
    tmp.replace(directory / STATE_FILE)


def ensure_campaign(client: ApiClient, directory: Path, spec: dict[str, Any], say: Any) -> dict[str, Any]:
    """The server's campaign of this folder (created the first time)."""
    known = (_state(directory).get(client.url) or {}).get("campaign_id")
    if known:
        try:
            found = client.get_json(f"/v1/campaigns/{known}")
        except ClientError as exc:
            if not str(exc).startswith("404"):
                raise
            say(f"campaign {known} is gone from {client.url}: creating a new one")
        else:
            if found.get("spec") != spec:
                raise InvalidInput(
                    str(directory / "campaign.yaml"),
                    f"changed since campaign {known} was created on {client.url} (remove "
                    f"{directory / STATE_FILE} to start a new campaign there)",
                )
            return found
    created = client.post_json("/v1/campaigns", json=spec)
    _remember(directory, client.url, created["id"])
    say(f"created campaign {created['id']} on {client.url}")
    return created


def sync_runs(client: ApiClient, directory: Path, campaign: dict[str, Any], texts: dict[str, str], say: Any) -> None:
    """Upload the folder's runs the server lacks; download the server's runs the folder lacks."""
    runs_url = campaign["links"]["runs"]
    remote = {r["name"]: r for r in client.get_json(runs_url)["items"]}
    for name, text in texts.items():
        digest = hashlib.sha256(text.encode()).hexdigest()
        if name in remote and remote[name]["sha256"] != digest:
            raise InvalidInput(str(directory / "runs" / name), f"differs from the run {name!r} the server's campaign "
                               f"{campaign['id']} already has (runs are never replaced: log it under a new name)")
    missing = {n: t for n, t in texts.items() if n not in remote}
    if missing:
        files = [("run", (n, t.encode(), "text/csv")) for n, t in missing.items()]
        client.post_json(runs_url, files=files)
        say(f"uploaded {len(missing)} run(s): {', '.join(missing)}")
    for name in remote:
        if name not in texts:
            (directory / "runs" / name).write_text(client.get_text(f"{runs_url}/{name}"))
            say(f"downloaded run {name} (on the server, not in the folder)")


def sync_rounds(client: ApiClient, directory: Path, campaign: dict[str, Any], local_rounds: int) -> list[dict[str, Any]]:
    """The server's rounds; its succeeded rounds the folder lacks are written as DIR/rounds/N/."""
    from jobs.campaign import write_round

    rounds = client.get_json(campaign["links"]["rounds"])["items"]
    done = [r for r in rounds if r["state"] == "succeeded"]
    if local_rounds > len(done):
        raise InvalidInput(str(directory / "rounds"), f"holds {local_rounds} rounds, the server's campaign "
                           f"{campaign['id']} {len(done)}: rounds run locally cannot be moved to a server "
                           f"(remove {directory / STATE_FILE}'s entry and start a new folder)")
    for r in done[local_rounds:]:
        write_round(client.get_json(f"{r['links']['self']}/result"), directory)
    return list(rounds)


def follow(client: ApiClient, status: dict[str, Any], say: Any) -> dict[str, Any]:
    """Print the round's progress lines until it ends; its final status."""
    final = status
    last = None
    for event in client.events_at(status["links"]["events"]):
        if isinstance(event.data, dict):
            final = event.data
            message = (final.get("progress") or {}).get("message")
            if message and message != last:
                last = message
                say(message)
    return final


def run_remote(args: argparse.Namespace) -> int:
    """The command (see the module docstring)."""
    from jobs.campaign import write_round
    from tuner.campaign import write_gains

    t0 = time.monotonic()

    def say(message: str) -> None:
        print(f"campaign: {time.monotonic() - t0:6.1f} s  {message}", file=sys.stderr, flush=True)

    directory = Path(args.directory)
    spec, texts, local_rounds = local_spec(directory)
    with ApiClient(args.url or default_url(), api_key=getattr(args, "api_key", None)) as client:
        campaign = ensure_campaign(client, directory, spec, say)
        sync_runs(client, directory, campaign, texts, say)
        rounds = sync_rounds(client, directory, campaign, local_rounds)
        active = [r for r in rounds if r["state"] in ("queued", "running")]
        if active:
            status = active[-1]
            say(f"following round {status['round']}, already {status['state']}")
        else:
            status = client.post_json(campaign["links"]["rounds"])
            say(f"round {status['round']} queued on {client.url} ({status['links']['self']})")
        final = follow(client, status, say)
        if final.get("state") != "succeeded":
            print(f"round {final.get('round')} {final.get('state')}: {final.get('error') or 'no result'}")
            return EXIT_FAILED
        result = client.get_json(f"{final['links']['self']}/result")
    out = write_round(result, directory)
    camp = result["gainset"].get("campaign", {})
    pred = camp.get("predicted", {})
    print(f"round {result['round']}: model {camp.get('structure', {}).get('chosen')} "
          f"(adequacy {camp.get('adequacy', {}).get('verdict')}), report {out / 'report.md'}")
    for x in camp.get("measured_vs_predicted", []):
        print(f"  {x['run']} (logged with round {x['logged_with_round']}'s gains): measured rmse "
              f"{x['measured']['rmse_deg']:.4g} deg, predicted {(x.get('predicted') or {}).get('rmse_deg')}")
    if not result["safe"]:
        print(f"no gains it can call safe: {result['reason']}; nothing written to {args.output or 'the gains file'}")
        return EXIT_FAILED
    if args.output:
        write_gains(args.output, result["gainset"])
    print(f"gains safe ({result['reason']}): predicted rmse {pred.get('rmse_deg'):.4g} deg "
          f"(range {pred.get('rmse_deg_range')}), max {pred.get('max_deg_worst'):.4f} deg worst; "
          f"written to {args.output or out / 'gains.json'}")
    return EXIT_OK


def cmd_campaign_url(args: argparse.Namespace) -> int:
    """`run_remote` with the CLI's error handling: bad input and refused requests exit 2 with one
    line; an unreachable or failing server exits 1."""
    try:
        return run_remote(args)
    except (InvalidInput, ClientError) as exc:
        print(f"tuner: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ServerError as exc:
        print(f"tuner: failed: {exc}", file=sys.stderr)
        return EXIT_FAILED
