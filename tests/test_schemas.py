"""The shipped JSON Schema of `ppsmm eval`'s result: a real evaluation validates against it, every field is
described, and a result missing a required field or holding a wrong type fails."""
import copy
import json
import tomllib
from pathlib import Path

import jsonschema
import pytest

from ppsmm.cli import main
from ppsmm.schemas import EVAL_RESULT, FOLDER, load_schema, schema_path

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def validator():
    schema = load_schema(EVAL_RESULT)
    jsonschema.Draft202012Validator.check_schema(schema)  # a well-formed draft 2020-12 schema
    return jsonschema.Draft202012Validator(schema)


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    """A real `ppsmm eval` of the shipped base: 2 Phone episodes of at most 8 steps."""
    out = tmp_path_factory.mktemp("schema") / "eval.json"
    assert main(["eval", "--task", "phone", "--method", "base", "--episodes", "2", "--seed-start", "1000",
                 "--num-envs", "1", "--set", "max_steps=8", "--out", str(out)]) == 0
    return out


def test_a_real_evaluation_and_its_episode_log_validate_against_the_schema(validator, evaluation):
    result = json.loads(evaluation.read_text())
    assert [e.message for e in validator.iter_errors(result)] == []
    assert result["gamma"] is None and result["key"]["gamma"] == 0.4  # the base steers nothing; the key is as ever
    header, *rows = (json.loads(line) for line in evaluation.with_suffix(".jsonl").read_text().splitlines())
    definitions = validator.schema["$defs"]
    for row in rows:  # the streamed rows are the result's `per_episode` rows, each tagged with the key and checked
        assert row.pop("key_id") == result["key_id"] and row.pop("check")
        jsonschema.validate(row, {**definitions["episode"], "$defs": definitions})
    assert header["key"] == result["key"] and rows == result["per_episode"] and result["episodes"] == 2


def _properties(node, path="$"):
    """(path, property schema) of every property the schema declares, at any depth."""
    if isinstance(node, dict):
        for name, child in node.get("properties", {}).items():
            yield f"{path}.{name}", child
        for key, child in node.items():
            yield from _properties(child, f"{path}/{key}")
    elif isinstance(node, list):
        for i, child in enumerate(node):
            yield from _properties(child, f"{path}[{i}]")


def test_every_field_of_the_schema_is_described(validator):
    definitions = validator.schema["$defs"]
    undescribed = [path for path, prop in _properties(validator.schema)
                   if not prop.get("description")
                   and not definitions.get(prop.get("$ref", "").removeprefix("#/$defs/"), {}).get("description")]
    assert undescribed == []
    # every top-level field is written, but `policy`: only for a lerobot checkpoint (`--policy`, `--extra-policies`)
    assert set(validator.schema["required"]) == set(validator.schema["properties"]) - {"policy"}


@pytest.mark.parametrize("edit, field", [
    (lambda r: r.pop("success_rate"), "'success_rate' is a required property"),
    (lambda r: r["per_episode"][0].pop("outcome"), "'outcome' is a required property"),
    (lambda r: r["key"].pop("machine"), "'machine' is a required property"),
    (lambda r: r.update(episodes="2"), "'2' is not of type 'integer'"),
    (lambda r: r["per_episode"][1].update(success=1), "1 is not of type 'boolean'"),
    (lambda r: r["machine"].update(precision="fp16"), "'fp16' is not one of ['fp32', 'bf16']"),
    (lambda r: r.update(ci95=[0.1]), "[0.1] is too short"),
    (lambda r: r.update(unrecorded=True), "Additional properties are not allowed ('unrecorded' was unexpected)"),
], ids=["no-success_rate", "row-without-outcome", "key-without-machine", "episodes-a-string", "success-an-int",
        "unknown-precision", "short-ci95", "undescribed-field"])
def test_a_result_missing_a_required_field_or_with_a_wrong_type_fails(validator, evaluation, edit, field):
    result = copy.deepcopy(json.loads(evaluation.read_text()))
    edit(result)
    messages = [e.message for e in validator.iter_errors(result)]
    assert field in messages, messages


def test_the_schema_ships_as_package_data():
    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["ppsmm"]
    package = ROOT / "ppsmm"
    shipped = {p for pattern in globs for p in package.glob(pattern)}
    assert schema_path(EVAL_RESULT) in shipped and schema_path(EVAL_RESULT).parent == FOLDER
    with pytest.raises(ValueError, match=r"schema 'eval-results': expected one of \['eval-result'\]"):
        schema_path("eval-results")
