"""Every option and argument of every `ugv` command says what it is in `--help`."""

import argparse
from collections.abc import Iterator

from runtime.cli import build_parser


def _undocumented(parser: argparse.ArgumentParser, path: str) -> Iterator[str]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _undocumented(sub, f"{path} {name}")
        elif not isinstance(action, argparse._HelpAction) and not action.help:
            yield f"{path} {'/'.join(action.option_strings) or action.dest}"


def test_every_option_of_every_command_has_help():
    missing = list(_undocumented(build_parser(), "ugv"))
    assert not missing, missing


def test_the_walk_reaches_nested_commands():
    # The check above would pass vacuously on a walk that never entered a subcommand.
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers().add_parser("outer").add_subparsers().add_parser("inner")
    sub.add_argument("--bare")
    assert list(_undocumented(parser, "x")) == ["x outer inner --bare"]
