"""The README's two commands stay true: CI runs exactly the README's test command."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands() -> list[str]:
    return re.findall(r"```bash\n(.+?)\n```", (ROOT / "README.md").read_text())


def test_ci_runs_the_readme_test_command():
    commands = _readme_commands()
    assert len(commands) >= 2, "README must start with the main-job and the test commands"
    test_cmd = commands[1]
    assert "pytest" in test_cmd
    ci_lines = [ln for ln in (ROOT / ".ci" / "run").read_text().splitlines() if ln and not ln.startswith("#")]
    assert test_cmd in ci_lines


def test_both_commands_install_cpu_torch_first():
    for cmd in _readme_commands()[:2]:
        assert cmd.index("pip install torch==2.13.0") < cmd.index('pip install -e ".[test]"')


def test_every_verb_in_the_pipeline_table_exists():
    """Each `gradcurriculum VERB [SUB]` of the README's table answers --help (a renamed verb fails here)."""
    from typer.testing import CliRunner

    from gradcurriculum.cli import app

    text = (ROOT / "README.md").read_text()
    verbs = set(re.findall(r"`gradcurriculum ((?:data|model|score|experiment) [a-z0-9-]+|[a-z-]+)", text))
    verbs |= {f"data {v}" for v in re.findall(r"`data ([a-z0-9-]+) ", text)}
    assert {"data split", "data merge", "data filter", "train", "report"} <= verbs
    for verb in sorted(verbs):
        result = CliRunner().invoke(app, [*verb.split(), "--help"])
        assert result.exit_code == 0, f"README names `gradcurriculum {verb}`, which fails: {result.output}"
