"""The `tuner` command: the composition root, the one module that wires every layer.

Exit codes: 0 success, 1 failure of the work itself, 2 bad input (a one-line message naming the
field on stderr).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from collections.abc import Callable, Sequence
from typing import Any

from models.errors import InvalidInput, NotFound, TunerError

Registrar = Callable[[Any], None]


def _fmt(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def cmd_simulate(args: argparse.Namespace) -> int:
    from tuner.gains import DEFAULT_GAINS, read_gains_option
    from tuner.plots import plot_result
    from tuner.simulate import simulate

    gains = read_gains_option(args.gains) if args.gains else DEFAULT_GAINS[args.controller]
    if args.substeps is not None and not 1 <= args.substeps <= 64:
        raise InvalidInput("--substeps", "must be an integer in 1..64")
    result = simulate(args.scenario, gains, args.controller, substeps=args.substeps)
    if args.plot:
        plot_result(result, args.plot)
    if args.json:
        print(json.dumps(result.to_dict()))
        return 0
    cert = result.certificate
    print(f"scenario {result.scenario.name}   controller {result.controller}   "
          f"RK4 substeps {result.substeps}{'' if result.converged else ' (NOT converged: metrics may be off by more than 0.5 %)'}")
    print("gains    " + " ".join(f"{k}={_fmt(v)}" for k, v in result.gains.items()))
    for name, value in result.metrics.items():
        print(f"  {name:<16} {_fmt(value)}")
    adm = "admissible" if cert.admissible else f"NOT admissible: {cert.reason}"
    extra = f" (q_min_eig {_fmt(cert.q_min_eig)})" if cert.q_min_eig is not None else ""
    print(f"certificate {adm}{extra}")
    if args.plot:
        print(f"plot written to {args.plot}")
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    from models.scenario import PRESET_NAMES, load_scenario

    if args.name:
        print(json.dumps(load_scenario(args.name).document(), indent=2))
    else:
        for name in PRESET_NAMES:
            print(name)
    return 0


def build_parser(registrars: Sequence[Registrar] = ()) -> argparse.ArgumentParser:
    from tuner.rollout import DEFAULT_SUBSTEPS

    parser = argparse.ArgumentParser(prog="tuner", description="Gain tuning for the barrel-cover servo controllers. "
                                     "Exit codes: 0 success; 1 the work failed (tune: the best gain set found "
                                     "violates a hard constraint); 2 bad input (one line naming the field).")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("simulate", help="simulate one gain set and print the metrics")
    p.add_argument("--scenario", default="paper-30m", help="preset name or JSON/YAML file (default paper-30m)")
    p.add_argument("--controller", default="absmc", choices=["absmc", "smc_dob", "smc", "pi"],
                   help="controller law (default absmc)")
    p.add_argument("--gains", help="FILE (bare {name: value} or a gain-set document) or k1=...,k2=...; "
                   "default: the paper's experimental gains (absmc) or the documented baseline defaults")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="OUT.png", help="write angle / error / control plot")
    p.add_argument("--substeps", type=int, default=None,
                   help="RK4 steps per sample (default: doubled from "
                        f"{DEFAULT_SUBSTEPS} until rmse agrees within 0.25 %%; the output names the substeps used)")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("scenarios", help="list the presets, or print one as JSON")
    p.add_argument("name", nargs="?", help="preset name or file")
    p.set_defaults(func=cmd_scenarios)

    for register in registrars:
        register(sub)
    return parser


def _tune_cli() -> Registrar:
    from tuner import tune_cli

    return tune_cli.register


def _calibrate_cli() -> Registrar:
    from tuner import calibrate_cli

    return calibrate_cli.register


def _export_cli() -> Registrar:
    from tuner import export_cli

    return export_cli.register


def _campaign_remote(args: argparse.Namespace) -> int:
    from api.campaign_client import cmd_campaign_url

    return cmd_campaign_url(args)


def _campaign_cli() -> Registrar:
    from tuner import campaign_cli

    return functools.partial(campaign_cli.register, remote=_campaign_remote)


def _jobs_cli() -> Registrar:
    from jobs import cli as jobs_cli

    return jobs_cli.register


def _api_cli() -> Registrar:
    from api import cli as api_cli

    return api_cli.register


# The other layers' subcommands and the module that registers them: only the one a command needs
# is imported (the service's FastAPI app alone costs ~0.8 s of start-up), all of them for --help.
REGISTRARS: tuple[tuple[tuple[str, ...], Callable[[], Registrar]], ...] = (
    (("tune", "batch", "compare"), _tune_cli),
    (("replay", "calibrate", "record"), _calibrate_cli),
    (("export",), _export_cli),
    (("campaign",), _campaign_cli),
    (("worker",), _jobs_cli),
    (("serve", "submit", "status", "result", "demo"), _api_cli),
)


def _registrars(command: str | None = None) -> list[Registrar]:
    """The registrars of the module that registers `command`, or of every module when `command`
    is None or not one of theirs (tuning, calibration, worker, service)."""
    wanted = [load for commands, load in REGISTRARS if command in commands]
    return [load() for load in wanted or [load for _, load in REGISTRARS]]


def _command_of(argv: Sequence[str]) -> str | None:
    """The subcommand named by `argv` (its first argument that is not an option), if any."""
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_registrars(_command_of(argv)))
    args = parser.parse_args(argv)
    try:
        code = args.func(args)
    except (InvalidInput, NotFound) as exc:
        print(f"tuner: error: {exc}", file=sys.stderr)
        return 2
    except TunerError as exc:
        print(f"tuner: failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("tuner: interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
