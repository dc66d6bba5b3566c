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


def test_the_help_gives_the_defaults_a_run_uses():
    from treecore.demo import DEMO_SIZES
    from treecore.params import MAX_LEVEL, PipelineParams

    helps = {(name, a.dest): a.help for name, sub in _subcommands().items() for a in sub._actions}
    defaults = PipelineParams()
    assert "default 512" in helps["demo", "size"] and "%d-%d" % DEMO_SIZES in helps["demo", "size"]
    for command in ("demo", "run"):
        assert f"1..{MAX_LEVEL}" in helps[command, "level"]
        assert f"default {defaults.reconstruct.grid.level}" in helps[command, "level"]
    assert f"default {defaults.reconstruct.update}" in helps["run", "update"]
    assert f"default {defaults.reconstruct.cutoff}" in helps["run", "cutoff"]
    assert f"default {defaults.textures.size}" in helps["run", "texture_size"]


def test_python_m_treecore_is_the_command_line():
    # `python -m treecore` said "No module named treecore.__main__": where the console script
    # is not on PATH (a --user install, a venv not activated) it is the way to call it
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "treecore", "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage: treecore ") and "demo" in done.stdout
    done = subprocess.run([sys.executable, "-m", "treecore", "render"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "usage: treecore render" in done.stderr


def test_the_readme_names_every_option_of_every_command():
    # the README's synopsis showed `treecore view BUNDLE [--port P]` without --host and
    # --no-lod, and `treecore demo --out DIR` without --size and --level
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme.split("\n## Command line\n", 1)[1].split("\n## ", 1)[0]
    missing = [f"{name} {opt}" for name, sub in _subcommands().items() for a in sub._actions
               for opt in a.option_strings if opt.startswith("--") and opt != "--help"
               and not re.search(rf"treecore {name} .*{re.escape(opt)}\b|`{re.escape(opt)}[ `]",
                                 section)]
    assert missing == []
