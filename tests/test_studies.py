"""Every registered study runs through `ppsmm study NAME` with its own flags, and `ppsmm studies` lists them."""
from __future__ import annotations

import importlib

import pytest

from ppsmm.cli import main
from ppsmm.registry import STUDIES


def test_studies_lists_every_registered_study_with_its_summary(capsys):
    assert main(["studies"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in out] == STUDIES.names() and len(out) >= 15
    assert any(line.startswith("stage2 ") and "[pps]" in line for line in out)


@pytest.mark.parametrize("name", STUDIES.names())
def test_every_study_module_has_a_main_and_its_help_names_the_study(name, capsys):
    study = STUDIES.get(name)
    assert callable(importlib.import_module(study.module).main)
    with pytest.raises(SystemExit) as exit_:
        main(["study", name, "--help"])
    assert exit_.value.code == 0
    assert f"ppsmm study {name}" in capsys.readouterr().out


def test_an_unknown_study_names_the_close_matches(capsys):
    assert main(["study", "stage3"]) == 2
    assert "did you mean 'stage2'?" in capsys.readouterr().err
