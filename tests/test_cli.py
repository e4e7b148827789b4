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


def test_commands_retain_freed_memory_before_they_run(monkeypatch, capsys):
    """`bodiff <command>` sets the allocator up (machine.retain_freed_memory) before the
    command's module is imported or run; help and unknown commands do not."""
    from bodiff_jax import machine

    calls = []
    monkeypatch.setattr(machine, "retain_freed_memory", lambda: calls.append("retain") or True)
    monkeypatch.setattr(cli.importlib, "import_module",
                        lambda name: calls.append(name) or pytest.fail("stop"))
    with pytest.raises(pytest.fail.Exception):
        cli.main(["fk", "--help"])
    assert calls == ["retain", "bodiff_jax.commands.fk"]
    calls.clear()
    assert cli.main(["--help"]) == 0 and cli.main(["no-such-command"]) == 2
    assert calls == []
