"""`tuner campaign DIR -o gains.json`: one round of a rig campaign (`tuner.campaign`)."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from typing import Any

from models.errors import InvalidInput


def cmd_campaign(args: argparse.Namespace) -> int:
    from tuner.campaign import run_round, write_gains

    if args.url is not None:  # the same round through a server (`api.campaign_client`)
        if args.remote is None:
            raise InvalidInput("--url", "this installation has no HTTP client")
        code: int = args.remote(args)
        return code
    if args.output is None:
        raise InvalidInput("-o", "required: where the gain set to deploy is written")

    t0 = time.monotonic()

    def progress(message: str) -> None:
        print(f"campaign: {time.monotonic() - t0:6.1f} s  {message}", file=sys.stderr, flush=True)

    result = run_round(args.directory, progress)
    camp = (result.gainset or {}).get("campaign", {})
    pred = camp.get("predicted", {})
    print(f"round {result.round}: model {camp.get('structure', {}).get('chosen')} "
          f"(adequacy {camp.get('adequacy', {}).get('verdict')}), report {result.directory / 'report.md'}")
    for x in camp.get("measured_vs_predicted", []):
        print(f"  {x['run']} (logged with round {x['logged_with_round']}'s gains): measured rmse "
              f"{x['measured']['rmse_deg']:.4g} deg, predicted {(x.get('predicted') or {}).get('rmse_deg')}")
    if not result.safe:
        print(f"no gains it can call safe: {result.reason}; nothing written to {args.output}")
        return 1
    write_gains(args.output, result.gainset or {})
    print(f"gains safe ({result.reason}): predicted rmse {pred.get('rmse_deg'):.4g} deg "
          f"(range {pred.get('rmse_deg_range')}), max {pred.get('max_deg_worst'):.4f} deg worst; written to {args.output}")
    return 0


def register(sub: Any, remote: Callable[[argparse.Namespace], int] | None = None) -> None:
    """Add `campaign`; `remote` runs it through a server (`--url`; the CLI's composition root
    passes `api.campaign_client.cmd_campaign_url`)."""
    p = sub.add_parser(
        "campaign",
        help="one round of a rig campaign: calibrate on every logged run, tune gains safe on the rig",
        description="One round of the campaign in DIR (DIR/campaign.yaml, DIR/runs/*.csv): choose the model "
        "structure on runs it did not fit, calibrate with model adequacy, tune robustly over what the data "
        "leaves uncertain, write DIR/rounds/N/ (calibrated.json, gains.json, report.md, fit.png) and the gains "
        "to deploy. Exit codes: 0 gains predicted safe (written to -o); 1 no gains it can call safe (nothing "
        "written; the report says why); 2 bad input (one line naming the file, row and column or the field). "
        "With --url the same round runs on a server (docs/campaign.md): the campaign is created there the "
        "first time (its id kept in DIR/.campaign-server.json), the runs it lacks uploaded, the round "
        "followed on stderr and written to DIR/rounds/N/ as locally; same exit codes.",
    )
    p.add_argument("directory", metavar="DIR", help="the campaign folder (campaign.yaml and runs/*.csv)")
    p.add_argument("-o", "--output", default=None, metavar="GAINS.json",
                   help="where the gain set to deploy is written (only when the round calls it safe; "
                        "required without --url)")
    p.add_argument("--url", default=None, help="run the round on this server (e.g. http://127.0.0.1:8000)")
    p.add_argument("--api-key", default=None, help="with --url: the API key (default $TUNER_API_KEY)")
    p.set_defaults(func=cmd_campaign, remote=remote)
