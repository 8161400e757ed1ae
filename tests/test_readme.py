"""README stays true: its FMU variable table is the one generated from fmu_plant/variables.py."""
from pathlib import Path

from fmu_plant.codegen import variables_markdown

README = Path(__file__).resolve().parent.parent / "README.md"


def test_readme_fmu_table_is_the_generated_one():
    text = README.read_text()
    block = text.split("<!-- fmu-variables:begin -->\n")[1].split("<!-- fmu-variables:end -->")[0]
    generated = [line for line in variables_markdown().splitlines() if line.startswith("|")]
    assert block.strip().splitlines() == generated


def test_readme_shows_the_ci_test_command():
    ci = (README.parent / ".ci" / "run").read_text()
    command = ".venv/bin/python -m pytest -q"
    assert command in README.read_text() and command in ci
