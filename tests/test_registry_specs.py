"""Registries and the (A1) spec check."""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

from ppsmm import ActionSpec, FlowSchedule, Registry, RegistryError, SensorSpec, SpecError, check_compatible
from ppsmm.specs import modality_of, spec_from_dict


def test_register_get_and_names():
    reg = Registry("widget")

    @reg.register("alpha")
    class Alpha: ...

    reg.register("alpine")(object)
    assert reg.get("alpha") is Alpha
    assert reg.names() == ["alpha", "alpine"] and reg.names("alph*") == ["alpha"]


def test_duplicate_name_raises():
    reg = Registry("widget")
    reg.register("a")(int)
    with pytest.raises(RegistryError, match="already registered"):
        reg.register("a")(float)


def test_unknown_name_lists_close_matches():
    reg = Registry("task")
    reg.register("marble")(int)
    reg.register("phone")(int)
    with pytest.raises(RegistryError) as err:
        reg.get("marbel")
    assert str(err.value).startswith("unknown task 'marbel'; did you mean 'marble'?")


def test_temporary_registration_is_removed():
    reg = Registry("widget")
    with reg.temporary("tmp", int):
        assert "tmp" in reg
    assert "tmp" not in reg and len(reg) == 0


def test_builtins_are_listed_on_first_access_in_a_fresh_interpreter(tmp_path):
    code = ("from ppsmm import BASES, ENCODERS, METHODS, TASKS; "
            "print(ENCODERS.names(), TASKS.names('pho*'), 'pps' in METHODS, len(BASES) >= 1)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    builtins = ['audio', 'pointcloud', 'pointcloud-bev', 'pointcloud-groups', 'pointcloud-peaks', 'rgb', 'state', 'text']
    assert out.stdout.split("\n")[-2] == f"{builtins} ['phone'] True True"


def test_make_task_builds_a_registered_task_in_a_fresh_interpreter_without_importing_the_test_bed(tmp_path):
    code = ("import os, sys; os.environ.pop('MUJOCO_GL', None); from ppsmm.envs import make_task; "
            "assert 'tasks' not in sys.modules; task = make_task('phone', image_size=16); "
            "print(type(task).__name__, os.environ['MUJOCO_GL'], task.action_spec.dim)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split("\n")[-2] == "PhoneTask egl 4"  # the package set the headless backend before mujoco


# The core reaches the test bed and the built-in encoders through the registries (`TASKS.get`, `make_task`,
# `SUITES.get`, `ENCODERS.get` and the encoders' declared `cpu_speedups`), never by importing them.
TEST_BED_IMPORTERS: dict[str, set[str]] = {}


def test_the_core_imports_neither_the_test_bed_nor_the_builtin_encoders():
    root = Path(__file__).resolve().parent.parent
    found = {}
    for path in sorted((root / "ppsmm").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else []
            roots = {n.split(".")[0] for n in names} & {"tasks", "encoders"}
            if roots:
                found.setdefault(str(path.relative_to(root)), set()).update(roots)
    assert found == TEST_BED_IMPORTERS


def test_a_missing_builtin_package_is_a_warning_not_a_crash():
    reg = Registry("widget", builtins=("ppsmm_test_no_such_package",))
    reg.register("mine")(int)
    with pytest.warns(UserWarning, match="built-in widgets of 'ppsmm_test_no_such_package' not loaded"):
        assert reg.names() == ["mine"]
    assert reg.get("mine") is int  # tried once: no second warning, no error


def test_a1_mismatch_names_both_sides():
    base = (ActionSpec(dim=4, horizon=15), FlowSchedule(denoising_steps=10))
    with pytest.raises(SpecError, match=r"action horizon: base=15 vs task_proxy=10"):
        check_compatible("base", *base, "task_proxy", ActionSpec(dim=4, horizon=10), FlowSchedule())
    with pytest.raises(SpecError, match=r"denoising steps: base=10 vs ref=5"):
        check_compatible("base", *base, "ref", ActionSpec(), FlowSchedule(denoising_steps=5))
    with pytest.raises(SpecError, match=r"action dim: base=4 vs proxy=7"):
        check_compatible("base", *base, "proxy", ActionSpec(dim=7), FlowSchedule())
    check_compatible("base", *base, "proxy", ActionSpec(), FlowSchedule())


def test_specs_round_trip_and_validate():
    spec = SensorSpec("audio", (2, 3200), "float32", 16000)
    assert SensorSpec.from_dict(spec.to_dict()) == spec
    with pytest.raises(TypeError):
        SensorSpec("rgb", (64, 64, 3), "uint9", 15)
    with pytest.raises(SpecError, match="execute_steps"):
        ActionSpec(horizon=15, execute_steps=16)
    with pytest.raises(SpecError, match="unknown ActionSpec keys"):
        spec_from_dict(ActionSpec, {"dim": 4, "horzon": 15})
    assert modality_of("pointcloud/front") == "pointcloud"
    with pytest.raises(SpecError, match="modality/name"):
        modality_of("front")
