"""`tuner export`: a gain set's controller as portable C with test vectors; `--check` builds and
replays them with the system compiler."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from models.errors import InvalidInput


def cmd_export(args: argparse.Namespace) -> int:
    from models.scenario import read_document
    from tuner.export import CHECK_FLAGS, check, export

    if args.check is not None:
        if args.gainset is not None or args.output is not None or args.scenario is not None:
            raise InvalidInput("--check", "takes only the export directory (no GAINSET, -o or --scenario)")
        result = check(args.check)
        print(result.output.rstrip())
        print(f"built with: {Path(result.compile_command[0]).name} {' '.join(CHECK_FLAGS)}")
        return 0 if result.passed else 1
    if args.gainset is None or args.output is None:
        raise InvalidInput("GAINSET" if args.gainset is None else "-o", "required: tuner export GAINSET -o DIR "
                           "(or tuner export --check DIR)")
    path = Path(args.gainset)
    if not path.is_file():
        raise InvalidInput("GAINSET", f"file not found: {args.gainset}")
    res = export(read_document(path), args.output, args.scenario, label=str(path))
    print(f"exported {res.files['header']}, {res.files['source']}, {res.files['harness']} and "
          f"{res.files['vectors']} ({res.samples} samples of {res.scenario}) to {res.directory}")
    print(f"check it: tuner export --check {res.directory}")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser(
        "export",
        help="write a gain set's controller as portable C99 with test vectors; --check builds and replays them",
        description="Write the controller of GAINSET as C99 (header, source: init + per-sample step), a "
        "closed-loop test-vector CSV (t_s, command_m3_per_s, angle_deg, load_pressure_mpa) and a C harness "
        "that replays it; or, with --check DIR, build that harness with the system compiler "
        "(-std=c99 -Wall -Wextra -Werror -pedantic) and replay. Exit codes: 0 written / replay within "
        "the tolerance; 1 replay outside it or the C does not compile; 2 bad input.",
    )
    p.add_argument("gainset", nargs="?", metavar="GAINSET", help="gain-set document (JSON/YAML) to export")
    p.add_argument("-o", "--output", metavar="DIR", help="directory to write the C files, vectors and export.json to")
    p.add_argument("--scenario", help="the rig the C is for and the vectors are simulated on: a name among the "
                   "gain set's tuning scenarios, a preset, a scenario file or a calibration result "
                   "(default: the gain set's first tuning scenario)")
    p.add_argument("--check", metavar="DIR", help="build the harness of an exported DIR and replay its vectors "
                   "(largest flow-demand difference, relative to the largest |command|, <= 1e-9)")
    p.set_defaults(func=cmd_export)
