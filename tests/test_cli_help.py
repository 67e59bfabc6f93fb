"""`pals --help` lists the commands from the group's summaries, without importing them."""

import subprocess
import sys

import click
import pytest
from click.testing import CliRunner
from repo_files import REPO

from pals_cli.main import COMMANDS, SUMMARIES, cli


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_each_summary_is_the_first_paragraph_of_the_commands_help(name):
    command = cli.get_command(click.Context(cli), name)
    assert command.help.split("\n\n")[0].replace("\n", " ").strip() == SUMMARIES[name]
    for limit in (20, 45, 70, 200):
        assert click.Command(name, help=SUMMARIES[name]).get_short_help_str(
            limit
        ) == command.get_short_help_str(limit)


def test_help_lists_every_command_as_click_would():
    out = CliRunner().invoke(cli, ["--help"], terminal_width=100).output
    listed = out.split("Commands:\n", 1)[1].splitlines()
    assert [line.split()[0] for line in listed if line.strip()] == sorted(COMMANDS)
    for name in COMMANDS:
        assert any(
            line.split()[0] == name and SUMMARIES[name][:20] in line
            for line in listed
            if line.strip()
        )


def test_help_imports_no_command_module():
    code = (
        "import sys; from pals_cli.main import cli\n"
        "try:\n    cli(['--help'])\nexcept SystemExit:\n    pass\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('numpy', 'pandas', 'pydrake', 'can', 'analysis', 'drake_systems', 'can_bridge')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip().splitlines()[-1] == "[]"
