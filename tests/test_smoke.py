"""The package imports and its console script answers."""

from sim.cli import main


def test_console_script_shows_help(capsys):
    assert main(["--help"]) == 0
    assert "linslam" in capsys.readouterr().out
