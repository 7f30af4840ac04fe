"""The README is assembled from docs/ and the schema: it must be up to date."""
import os
import sys

from conftest import REPO


def test_readme_is_current():
    sys.path.insert(0, os.path.join(REPO, "docs"))
    from build_readme import build
    with open(os.path.join(REPO, "README.md")) as f:
        assert f.read() == build(), "README.md is stale: run .venv/bin/python docs/build_readme.py"


def test_readme_names_the_two_commands():
    text = open(os.path.join(REPO, "README.md")).read()
    assert "make run" in text and "make test" in text
    ci = open(os.path.join(REPO, ".ci", "run")).read()
    assert "make test" in ci


def _error_classes(base):
    for cls in base.__subclasses__():
        yield cls
        yield from _error_classes(cls)


def test_the_exit_code_table_lists_every_code_the_command_line_uses():
    import inspect
    import re
    from mpisph import cli, errors
    text = open(os.path.join(REPO, "README.md")).read()
    section = text[text.index("### Exit codes and errors"):]
    table = section[section.index("| code |"):]
    table = table[:table.index("\n\n")]
    rows = dict(re.findall(r"^\| ([^|]+?) \| (.+) \|$", table, re.M))
    documented = set(rows) - {"code", "---"}
    classes = [errors.MpisphError, *_error_classes(errors.MpisphError)]
    used = {"0", str(cli.INTERRUPTED)} | {str(cls.exit_code) for cls in classes}
    # every literal exit code in cli.py (return N, Abort(N)) is one of them
    literals = set(re.findall(r"(?:return|Abort\()\s*(\d+)\b", inspect.getsource(cli)))
    assert literals <= used, literals - used
    assert documented == used | {"128 + N"}, documented ^ (used | {"128 + N"})
    # the --help text names each code too
    assert all(re.search(rf"\b{code}\b", cli.USAGE.split("exit codes:")[1]) for code in used)
