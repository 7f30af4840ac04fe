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
