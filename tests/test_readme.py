"""The README as a newcomer reads it: every flag it names is a flag of the script it goes with, and every file
or folder it names exists. Bugs caught: a flag renamed or removed while the README kept it (a copy-paste
command that no longer parses), a doc or figure moved or deleted under its link."""

import dataclasses
import os
import re

import plad_dqn_jax as dqn
import plad_sac_jax as sac
import report
import sweep

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OTHERS = {"--logdir", "--help", "--vs-sbx"}  # tensorboard's, every script's, benchmarks/sac_sps.py's
NOT_FILES = ("runs/", "sweeps/", ".sbx/", ".venv", "my_copy.py", "my_sac_variant.py", "{exp_name}", "louieworth/")


def readme() -> str:
    with open(os.path.join(ROOT, "README.md")) as f:
        return f.read()


def test_every_flag_the_readme_names_exists():
    known = set(OTHERS)
    for args_type in (sac.Args, dqn.Args, sweep.Args, report.Args):
        for field in dataclasses.fields(args_type):
            name = "--" + field.name.replace("_", "-")
            known |= {name, "--no-" + name[2:]}
    named = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", readme()))
    assert named, "the README names no flag"
    assert not named - known, sorted(named - known)


def test_every_file_the_readme_names_exists():
    text = readme()
    names = set(re.findall(r"`([^`\s]+\.(?:py|md|png|patch|sh|txt|npz))`", text))
    names |= set(re.findall(r"`((?:docs|benchmarks|tests|tools)/[^`\s]*)`", text))
    names |= set(re.findall(r"\]\(([^)]+)\)", text))  # links and images
    checked = [n for n in names if not any(part in n for part in NOT_FILES)]
    assert len(checked) > 10
    missing = [n for n in checked if not os.path.exists(os.path.join(ROOT, n.split("#")[0]))]
    assert not missing, missing
