"""The ``cps-bench`` console command: every command's ``--help`` prints usage and exits 0."""

from __future__ import annotations

import subprocess
import sys

import pytest

from cps_bench.runner.console import COMMANDS, main


def test_top_level_help_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: cps-bench")
    for name in COMMANDS:
        assert f"  {name} " in out


def test_no_command_prints_usage_and_fails(capsys):
    assert main([]) == 2
    assert "usage: cps-bench" in capsys.readouterr().out


def test_unknown_command_is_one_line(capsys):
    assert main(["trian"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: unknown command 'trian'; one of run, evaluate, report, sync, ui"]


@pytest.mark.parametrize("name", [n for n in COMMANDS if n != "run"])
def test_every_command_help_exits_0(name, capsys):
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    assert "usage:" in capsys.readouterr().out


@pytest.mark.parametrize("args", [pytest.param(["-m", "cps_bench.runner.console", "run", "--help"], marks=pytest.mark.slow),
                                  pytest.param(["-m", "cps_bench.runner.reevaluate", "--help"], marks=pytest.mark.slow),
                                  ["-m", "cps_bench.report", "--help"],  # the package's __main__
                                  pytest.param(["-m", "cps_bench.runner.reevaluate", "-h"], marks=pytest.mark.slow)])  # fmt: skip
def test_help_in_a_process_exits_0(args):
    out = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "usage" in out.stdout.lower() or "powered by hydra" in out.stdout.lower()
