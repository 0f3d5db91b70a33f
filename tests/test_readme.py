"""The README's fresh-machine commands stay true: CI runs the README's test command, the serve command
names real options, and the packages list matches the folders."""

import re
import tomllib

from conftest import REPO


def test_ci_runs_the_readme_test_command():
    readme = (REPO / "README.md").read_text()
    ci = (REPO / ".ci" / "run").read_text()
    cmd = "python -m pytest -q -ra"
    assert f"```bash\n{cmd}\n```" in readme
    assert re.search(rf"^{re.escape(cmd)}$", ci, re.M), ".ci/run must end with the README's test command"
    assert "bash .ci/run" in readme
    assert 'pip install -e ".[server]" && crt6d serve' in readme


def test_declared_packages_match_folders():
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    declared = set(cfg["packages"])
    roots = cfg["package-dir"]
    found = set()
    for name, folder in roots.items():
        base = REPO / folder
        for init in base.rglob("__init__.py"):
            rel = init.parent.relative_to(base)
            if "venv" in rel.parts or "__pycache__" in rel.parts:
                continue
            found.add(".".join([name, *rel.parts]) if rel.parts else name)
    assert found == declared, (found ^ declared)


def test_readme_stays_under_20000_bytes():
    """The README is for users; detail goes to docs/ (architecture, training record, own objects)."""
    size = len((REPO / "README.md").read_bytes())
    assert size < 20_000, f"README.md is {size} bytes: move detail into docs/"
