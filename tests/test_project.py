"""The set-up a new user follows: the README's commands and CI stay the same."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    quick_start = text.split("## Quick start", 1)[1].split("###", 1)[0]
    return re.findall(r"```bash\n(.+?)\n```", quick_start)[:2]  # the two set-up commands


def test_ci_runs_the_readme_test_command():
    main_job, test_command = readme_commands()
    assert "pytest" in test_command and "hpo-nowcast study --cell gru" in main_job
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert test_command in ci


def test_install_commands_pin_the_cpu_torch():
    for command in readme_commands():
        assert "-c constraints.txt" in command
    pins = (ROOT / "constraints.txt").read_text()
    assert re.search(r"^torch==2\.13\.0$", pins, re.MULTILINE)
