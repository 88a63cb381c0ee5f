"""JSON Schemas (draft 2020-12) of the files ppsmm writes, shipped as package data: the field documentation of
those files, and what tests check them against.

- `eval-result.schema.json`: the result JSON of `ppsmm eval --out FILE.json` (`ppsmm.evaluation.evaluate`).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

FOLDER = Path(__file__).resolve().parent
EVAL_RESULT = "eval-result"


def schema_path(name: str) -> Path:
    """The file of schema `name` (e.g. `eval-result`); a ValueError naming the shipped ones for another name."""
    path = FOLDER / f"{name}.schema.json"
    if not path.is_file():
        known = sorted(p.name.removesuffix(".schema.json") for p in FOLDER.glob("*.schema.json"))
        raise ValueError(f"schema {name!r}: expected one of {known}, got no such file {path}")
    return path


def load_schema(name: str) -> dict[str, Any]:
    """Schema `name` as a dict (validate with e.g. `jsonschema.Draft202012Validator(load_schema(name))`)."""
    return json.loads(schema_path(name).read_text())
