"""The repository's promises about itself: versions, README commands, CI."""

from __future__ import annotations

import re
from pathlib import Path

import gdmvs

ROOT = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```bash\n(.*?)\n```", text, flags=re.S)


def test_version_is_single_sourced():
    text = (ROOT / "src/gdmvs/_version.py").read_text()
    assert f'"{gdmvs.__version__}"' in text
    assert "version =" not in (ROOT / "pyproject.toml").read_text().split("[project.optional")[0]


def test_ci_runs_the_readme_test_command():
    test_cmd = readme_commands()[1].split("&&")[-1].strip()
    ci = (ROOT / ".ci/run").read_text().splitlines()
    assert test_cmd in [line.strip() for line in ci]


def test_changelog_is_keep_a_changelog():
    text = (ROOT / "CHANGELOG.md").read_text()
    assert "## [Unreleased]" in text and "Keep a Changelog" in text
