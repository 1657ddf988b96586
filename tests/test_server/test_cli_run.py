"""`rcm-console run` and `rcm-console scenarios`: output contract and bad input."""

import json
import subprocess
import sys
import tomllib

import pytest

from controller.scenario import build_scenario, load_scenario
from server.cli import main

CLI = [sys.executable, "-m", "server.cli"]


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=120)


def test_run_json_has_the_promised_keys(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--scenario", "phantom-master-slave", "--strategy", "fixed",
                 "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("scenario", "strategy", "steps", "mean_force_mN", "peak_force_mN",
                "theta1_range_rad", "theta2_range_rad", "mean_rcm_error_mm"):
        assert key in result
    assert result["scenario"] == "phantom-master-slave"
    assert result["strategy"] == "fixed"
    assert result["steps"] == 80


def test_run_summary_is_readable(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--scenario", "phantom-master-slave", "--set", "beta_mN=50"]) == 0
    out = capsys.readouterr().out
    assert "mean |tau|" in out and "mN" in out


def test_set_changes_the_run(capsys: pytest.CaptureFixture[str]) -> None:
    main(["run", "--scenario", "phantom-master-slave", "--json"])
    default = json.loads(capsys.readouterr().out)
    main(["run", "--scenario", "phantom-master-slave", "--json", "--set",
          "controller.beta_mN=300"])
    changed = json.loads(capsys.readouterr().out)
    assert changed["mean_force_mN"] != default["mean_force_mN"]


@pytest.mark.parametrize(("args", "message"), [
    (["--scenario", "no-such-scenario"], "unknown scenario"),
    (["--scenario", "phantom-sweep", "--strategy", "magic"], "invalid choice"),
    (["--scenario", "phantom-sweep", "--set", "no_such_key=1"], "unknown key"),
    (["--scenario", "phantom-sweep", "--set", "beta_mN=abc"], "invalid value for beta_mN"),
    (["--scenario", "phantom-sweep", "--set", "beta_mN=-5"], "beta_mN must be in [0, 10000] mN"),
    (["--scenario", "phantom-sweep", "--set", "strategy=\"magic\""], "unknown strategy"),
    (["--scenario", "phantom-sweep", "--set", "run.step_s=0"], "step_s"),
    (["--scenario", "phantom-sweep", "--set", "beta_mN"], "key=value"),
    (["--scenario", "phantom-sweep", "--seed", "-1"], "seed"),
])
def test_bad_input_exits_2_with_one_line(args: list[str], message: str) -> None:
    result = run_cli("run", *args)
    assert result.returncode == 2
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr


@pytest.mark.slow  # a subprocess of the command line: its imports take seconds
def test_scenarios_list_and_show_round_trip(tmp_path) -> None:
    listing = run_cli("scenarios", "list")
    assert listing.returncode == 0
    names = [line.split()[0] for line in listing.stdout.splitlines()]
    assert names == ["phantom-master-slave", "phantom-sweep", "porcine-sweep"]
    shown = run_cli("scenarios", "show", "porcine-sweep")
    assert shown.returncode == 0
    copy = tmp_path / "mine.toml"
    copy.write_text(shown.stdout.replace("l_r = 3.0", "l_r = 2.0"))
    edited = load_scenario(str(copy))
    assert edited.controller.l_r == 2.0
    assert build_scenario(tomllib.loads(shown.stdout)).controller.l_r == 3.0
    result = run_cli("run", "--scenario", str(copy), "--json")
    assert result.returncode == 0 and json.loads(result.stdout)["scenario"] == "porcine-sweep"
    assert run_cli("scenarios", "show", "nope").returncode == 2


def test_malformed_scenario_file_is_a_clear_error(tmp_path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [unclosed\n")
    result = run_cli("run", "--scenario", str(bad))
    assert result.returncode == 2 and "invalid TOML" in result.stderr
    incomplete = tmp_path / "incomplete.toml"
    incomplete.write_text('name = "x"\n[run]\nstep_s = 0.1\n[master]\nkind = "dance"\n')
    result = run_cli("run", "--scenario", str(incomplete))
    assert result.returncode == 2 and "master.kind" in result.stderr
