"""The README's quickstart runs as written, and the usage doc names what the code has."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from sb3_emix.zoo.cli import build_parser
from sb3_emix.zoo.presets import FAMILIES, HYPERPARAMS_DIR, read_data_file

README = Path(__file__).resolve().parent.parent / "README.md"
USAGE = Path(__file__).resolve().parent.parent / "docs" / "usage.md"
NUMBERS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten")


def quickstart() -> str:
    section = README.read_text().split("## Quickstart", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def usage_section(heading: str) -> str:
    return USAGE.read_text().split(f"\n## {heading}\n", 1)[1].split("\n## ", 1)[0]


@pytest.mark.slow
def test_readme_quickstart_runs_as_written(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    exec(compile(quickstart(), "README.md quickstart", "exec"), {"__name__": "__main__"})
    assert "greedy team return" in capsys.readouterr().out
    assert (tmp_path / "emix_spread.zip").exists()


def test_the_usage_doc_lists_every_command_of_the_parser_and_gives_each_a_section():
    commands = set(build_parser()._subparsers._group_actions[0].choices)
    section = usage_section("Command line")
    sentence = re.search(r"has (\w+) commands: (.*?) \(", " ".join(section.split())).groups()
    assert NUMBERS.index(sentence[0]) == len(commands), sentence
    assert set(re.findall(r"`(\w+)`", sentence[1])) == commands, sentence[1]
    assert set(re.findall(r"^### `sb3-emix (\w+)", section, re.M)) == commands


def test_the_usage_doc_names_every_preset_in_the_row_of_its_family_file():
    rows = dict(re.findall(r"^\| `(\w+)\.yml` \| ([^|]+) \|", usage_section("Presets"), re.M))
    assert sorted(rows) == sorted(FAMILIES)
    for family, names in rows.items():
        table = read_data_file(HYPERPARAMS_DIR / f"{family}.yml", "preset file")
        assert re.findall(r"`([^`]+)`", names) == list(table), family
