"""The README's promises: the two set-up commands come first, every documented command exists."""

import re
from pathlib import Path

from services.cli import build_parser

README = Path(__file__).resolve().parents[1] / "README.md"


def _subcommands(parser):
    for action in parser._actions:  # argparse keeps subparsers here
        if action.__class__.__name__ == "_SubParsersAction":
            return action.choices
    return {}


def test_readme_starts_with_the_two_setup_commands_and_ci_runs_the_test_one():
    text = README.read_text()
    first_block = re.search(r"```bash\n(.*?)```", text, re.S).group(1).strip().splitlines()
    assert len(first_block) == 2
    assert "pfc up" in first_block[0]
    assert "pytest" in first_block[1]
    ci = (README.parent / ".ci" / "run").read_text()
    assert first_block[1].split("&&")[-1].strip() in ci


def test_every_documented_command_exists():
    top = _subcommands(build_parser())
    documented = set(re.findall(r"`pfc ([a-z]+)", README.read_text()))
    assert documented, "no command found in the README"
    missing = documented - set(top)
    assert not missing, f"README documents commands the CLI does not have: {missing}"
    serve = _subcommands(top["serve"])
    for target in ("bench", "fastloop", "windid", "recorder"):
        assert target in serve
