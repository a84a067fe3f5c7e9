"""The README cannot drift from the code: its Python examples run, its ``msfnet-caffe`` commands name real
subcommands and options, the repository files they name exist, and every relative link of the README and the
docs pages points at a file that exists."""
from __future__ import annotations

import argparse
import importlib.util
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from msfnet_caffe.cli.command_line import _build_parser

REPO = Path(__file__).resolve().parent.parent
README = (REPO / "README.md").read_text()
BLOCKS = re.findall(r"```(\w*)\n(.*?)```", README, flags=re.S)
# Repository folders whose files a command reads as they are in a clone (outputs and placeholders live elsewhere).
INPUT_FOLDERS = ("prototxt/", "tests/", "docs/", "benchmarks/")


def command_lines() -> list[str]:
    """Each command of the README's shell blocks, continuation lines joined and comments dropped."""
    lines = []
    for language, block in BLOCKS:
        if language:
            continue
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].split(" # ")[0].strip()
            if line:
                lines.append(line)
    return lines


def msfnet_commands() -> list[list[str]]:
    """The ``msfnet-caffe`` invocations (also ``python -m msfnet_caffe`` / ``torchrun ... -m msfnet_caffe``), as
    the words after the program name."""
    found = []
    for line in command_lines():
        for part in line.split("&&"):
            words = shlex.split(part.replace("[", " ").replace("]", " "))
            if "msfnet-caffe" in words:
                found.append(words[words.index("msfnet-caffe") + 1:])
            elif "msfnet_caffe" in words and words[words.index("msfnet_caffe") - 1] == "-m":
                found.append(words[words.index("msfnet_caffe") + 1:])
    return found


def subcommand_options() -> dict[str, set[str]]:
    parser = _build_parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {name: {option for action in sub._actions for option in action.option_strings}
            for name, sub in subparsers.choices.items()}


def test_the_readme_has_commands_and_examples_to_check():
    assert len(msfnet_commands()) >= 15 and sum(language == "python" for language, _ in BLOCKS) >= 2


@pytest.mark.parametrize("words", msfnet_commands(), ids=lambda words: " ".join(words)[:60])
def test_each_command_names_a_real_subcommand_its_options_and_existing_files(words):
    options = subcommand_options()
    command, arguments = words[0], words[1:]
    assert command in options, f"msfnet-caffe {command}: no such command (known: {sorted(options)})"
    for word in arguments:
        for piece in word.split("|"):
            flag = piece.split("=")[0]
            if flag.startswith("--"):
                assert flag in options[command], f"msfnet-caffe {command}: no option {flag}"
        if word.startswith(INPUT_FOLDERS) and "{" not in word:
            assert (REPO / word).exists(), f"msfnet-caffe {command}: {word} does not exist"


def test_the_python_modules_it_runs_exist():
    modules = re.findall(r"python -m (msfnet_caffe[\w.]*)", README)
    assert modules
    for module in modules:
        assert importlib.util.find_spec(module) is not None, module


@pytest.mark.parametrize("index", [i for i, (language, _) in enumerate(BLOCKS) if language == "python"])
def test_each_python_example_runs(index, tmp_path):
    # In a folder of its own (an example may write a file), with the repository's inputs reachable as in a clone.
    for name in ("tests", "prototxt"):
        (tmp_path / name).symlink_to(REPO / name)
    done = subprocess.run([sys.executable, "-c", BLOCKS[index][1]], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300, env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin",
                                            "PYTHONPATH": str(REPO)})
    assert done.returncode == 0, done.stderr[-3000:]


def test_the_net_command_of_the_readme_runs():
    words = next(words for words in msfnet_commands() if words[0] == "net")
    done = subprocess.run([sys.executable, "-m", "msfnet_caffe", *words], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "Total parameters: " in done.stdout and "Memory (estimated from the shapes): " in done.stdout


@pytest.mark.parametrize("page", ["README.md", *sorted(str(p.relative_to(REPO)) for p in (REPO / "docs").glob("*.md"))])
def test_every_relative_link_points_at_a_file(page):
    text = (REPO / page).read_text()
    targets = re.findall(r"\]\(([^)\s]+)\)", text)
    for target in targets:
        if re.match(r"[a-z]+://", target) or target.startswith("#"):
            continue
        path = (REPO / page).parent / target.split("#")[0]
        assert path.exists(), f"{page}: the link {target} points at nothing"
