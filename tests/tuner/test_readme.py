"""The README and docs/ say what the command line does: the README's CLI table names every
subcommand and option `--help` lists (and no other), every option has a description, and the
documents link only to files in the repository (issue 20)."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from tuner.cli import _registrars, build_parser

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))


def subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser(_registrars())
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def arguments(p: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in p._actions if not isinstance(a, argparse._HelpAction) and a.help != argparse.SUPPRESS]


def cli_rows() -> list[str]:
    text = README.read_text()
    section = text.split("\n## CLI\n", 1)[1].split("\n## ", 1)[0]
    return [line for line in section.splitlines() if line.startswith("| `tuner ")]


def _has(token: str, text: str) -> bool:
    return re.search(rf"(?<![\w-]){re.escape(token)}(?![\w-])", text) is not None


def test_the_readme_cli_table_names_every_subcommand_and_option():
    rows = cli_rows()
    for name, p in subcommands().items():
        mine = [r for r in rows if re.search(rf"`tuner {re.escape(name)}(?![\w-])", r)]
        assert mine, f"README CLI table: no row for `tuner {name}`"
        text = " ".join(mine)
        for a in arguments(p):
            if a.option_strings:
                assert any(_has(o, text) for o in a.option_strings), f"tuner {name}: {a.option_strings} not in the README"
            else:
                label = (a.metavar or a.dest).upper()
                assert label.split("|")[0] in text.upper(), f"tuner {name}: positional {label} not in the README"


def test_the_readme_cli_table_names_no_option_that_does_not_exist():
    commands = subcommands()
    for row in cli_rows():
        cell = re.split(r"(?<!\\)\|", row)[1]  # the command cell (`\|` is a | inside it)
        named = re.findall(r"`tuner ([a-z]+)", cell)
        known = {o for n in named for a in arguments(commands[n]) for o in a.option_strings}
        for option in re.findall(r"(?<![\w-])(--?[a-z][\w-]*)", cell):
            assert option in known, f"README CLI table: {option} is no option of tuner {', '.join(named)}"


def test_every_option_has_a_description_and_tune_names_its_exit_codes():
    commands = subcommands()
    for name, p in commands.items():
        for a in arguments(p):
            assert a.help and a.help.strip(), f"tuner {name} {a.option_strings or a.dest}: no help text"
    text = commands["tune"].format_help()
    assert "Exit codes" in text and all(f"{c} " in text for c in ("0", "1", "2"))


def _slug(heading: str) -> str:
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_readme_and_docs_link_only_to_files_in_the_repository():
    for doc in [README, *DOCS]:
        text = doc.read_text()
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            path, _, anchor = target.partition("#")
            resolved = (doc.parent / path).resolve() if path else doc
            assert resolved.is_relative_to(ROOT), f"{doc.name}: {target} is outside the repository"
            assert resolved.exists(), f"{doc.name}: {target} does not exist"
            if anchor and resolved.suffix == ".md":
                headings = {_slug(h) for h in re.findall(r"^#+ (.+)$", resolved.read_text(), re.M)}
                assert anchor in headings, f"{doc.name}: no heading #{anchor} in {resolved.name}"


def test_the_readme_stays_short_and_within_the_repository():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    assert "shared/" not in text and "PROBLEM.md" not in text
