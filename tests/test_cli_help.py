"""Every sub-command's --help prints and exits 0 (a '%' in a help string once broke one)."""

import subprocess
import sys
from importlib.metadata import entry_points

import pytest

COMMANDS = sorted(ep.name for ep in entry_points(group="jaxsusp.commands"))


def test_every_entry_point_is_known():
    assert {"simulate", "design", "certify", "search", "grid", "tune", "bode", "report"} <= set(COMMANDS)


@pytest.mark.parametrize("command", COMMANDS)
def test_help_of_each_command(command):
    p = subprocess.run([sys.executable, "-m", "jaxsusp.cli", command, "--help"], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.startswith(f"usage: jaxsusp {command}") and "options:" in p.stdout
