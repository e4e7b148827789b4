"""The `bodiff` dispatcher: help, version, unknown commands, and every subcommand's --help."""

import subprocess
import sys

import pytest

from bodiff_jax import cli


def test_help_lists_every_command(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in out


def test_unknown_command_is_a_usage_error(capsys):
    assert cli.main(["no-such-command"]) == 2
    assert "unknown command" in capsys.readouterr().err


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_subcommand_help(name):
    # Each subcommand parses its own argv; --help must exit 0 and print a usage line.
    proc = subprocess.run(
        [sys.executable, "-m", "bodiff_jax", name, "--help"],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "usage" in proc.stdout.lower()
