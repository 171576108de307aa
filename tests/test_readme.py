"""Every code block in the README runs as written, from a directory that is
not the repository, on the shipped sample data (issue 9 section 5).

Python blocks run in a subprocess; bash blocks run line by line in bash,
except the lines that install software, start a server or take minutes
(``pip install``, ``panel serve``, ``scripts/test.sh``, ``ksbcore
simulate`` and the archival path that reads its output, ``ksbcore prepare``
and ``--data prepared``): for those that are ``ksbcore`` commands the command line is
parsed by the real argument parser, so an option the README names exists.
The TOML block is checked against the manifest schema with the sample
data's files, and the README's key tables are the schema's own.
"""

import os
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from ksbcore import cli, io
from ksbcore.manifest import parse_manifest, schema_markdown

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()
BLOCKS = re.findall(r"^```(\w+)\n(.*?)^```", README, flags=re.S | re.M)
NOT_RUN = ("pip install", "panel serve", "scripts/test.sh", "ksbcore simulate", "ksbcore prepare", "--data prepared")


def _env():
    return dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                MPLBACKEND="Agg")


def _blocks(language):
    return [code for lang, code in BLOCKS if lang == language]


def test_the_readme_has_its_blocks():
    assert len(_blocks("python")) >= 2 and len(_blocks("bash")) >= 2 and len(_blocks("toml")) == 1


@pytest.mark.parametrize("index", range(len(_blocks("python"))))
def test_python_block_runs_from_another_directory(tmp_path, index):
    code = _blocks("python")[index]
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_env(), capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, f"README python block {index + 1} failed:\n{code}\n{done.stderr[-3000:]}"


def _bash_lines():
    lines = []
    for block in _blocks("bash"):
        for line in block.splitlines():
            if line.strip() and not line.lstrip().startswith("#"):
                lines.append(line)
    return lines


def test_bash_blocks_run_from_another_directory(tmp_path):
    script, parsed = ["set -euo pipefail"], 0
    for line in _bash_lines():
        if any(marker in line for marker in NOT_RUN):
            command = line.split("#")[0].split("&&")[-1].strip()
            if command.startswith("ksbcore "):
                cli._parser().parse_args(shlex.split(command)[1:])  # SystemExit if an option is wrong
                parsed += 1
            continue
        script.append(line)
    done = subprocess.run(["bash", "-c", "\n".join(script)], cwd=tmp_path, env=_env(), capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, f"README bash lines failed:\n{chr(10).join(script)}\n{done.stderr[-3000:]}"
    assert parsed >= 1
    assert (tmp_path / "moments.ecsv").is_file() and (tmp_path / "results" / "stats.ecsv").is_file()


def test_the_toml_example_is_a_valid_manifest_of_the_sample_files():
    (text,) = _blocks("toml")
    data = io.sample_data_path()
    top, fields, warnings = parse_manifest(tomllib.loads(text), "README.md", data)
    assert warnings == []
    assert top["truth"].is_file()
    for entry in fields:
        assert entry["image"].is_file() and entry["catalogue"].is_file()


def test_the_readme_lists_every_manifest_key_from_the_schema():
    assert schema_markdown() in README


def test_sample_data_are_found_from_any_directory(tmp_path):
    code = "import ksbcore; from ksbcore.pipeline import Pipeline; print(Pipeline().dataset.name)"
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_env(), capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and "Simulated WFPC2" in done.stdout, done.stderr
