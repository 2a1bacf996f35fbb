"""The README is what a newcomer runs: its commands and the metrics.jsonl fields must stay true."""
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_every_metrics_field_is_documented():
    from selfdreamer.cloud.telemetry.schema import METRICS_FIELDS
    documented = set(re.findall(r"^\| `([^`]+)` \|", README, flags=re.M))
    missing = sorted(set(METRICS_FIELDS) - documented)
    assert not missing, f"metrics.jsonl fields missing from README.md: {missing}"


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "bash tests/run.sh" in README and "bash tests/run.sh" in ci
    assert "bash deploy/run.sh" in README and (ROOT / "deploy" / "run.sh").is_file()


def test_every_console_script_in_the_readme_exists():
    import tomllib
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    named = set(re.findall(r"`(selfdreamer-[a-z]+)", README))
    assert named <= set(scripts), sorted(named - set(scripts))
