"""README stays true: it shows the exact test command CI runs, and its links resolve."""
import re
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_shows_the_ci_test_command():
    ci = (README.parent / ".ci" / "run").read_text()
    command = ".venv/bin/python -m pytest -q -n 2 --dist loadfile\n"
    assert command in README.read_text() and command in ci


def test_every_relative_link_of_the_docs_resolves():
    docs = [README, *sorted((README.parent / "docs").glob("*.md"))]
    broken = []
    for doc in docs:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", doc.read_text()):
            if "://" in target:
                continue
            if not (doc.parent / target).exists():
                broken.append(f"{doc.name}: {target}")
    assert not broken, broken
