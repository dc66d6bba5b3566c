"""``treecore <command> --help`` explains every argument (README, "Command line")."""
import argparse

from treecore.cli import build_parser


def _subcommands():
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


def test_every_argument_of_every_command_has_a_help_text():
    # calibrate, matte and bench showed a bare --out, and render, export and view a bare bundle
    bare = [f"{name} {a.dest}" for name, sub in _subcommands().items() for a in sub._actions
            if not a.help and not isinstance(a, argparse._HelpAction)]
    assert bare == []


def test_the_help_gives_the_defaults_the_readme_gives():
    helps = {(name, a.dest): a.help for name, sub in _subcommands().items() for a in sub._actions}
    assert "512" in helps["demo", "size"] and "64-2048" in helps["demo", "size"]
    assert "default 4" in helps["demo", "level"]
    assert "default weighted" in helps["run", "update"]
    assert "default 8" in helps["run", "texture_size"]
