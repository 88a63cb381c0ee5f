"""Mesh objects (`tasks.meshes`): scaling, the closed-surface check, mass properties, convex parts, the cache; and
the mug of `marble-mug`, which must stand still on the table and whose parts must fill about its volume."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest
import trimesh

import tasks
from tasks import scene
from tasks.meshes import MeshError, MeshObject, MeshOptions, mesh_object, solidity
from tasks.mug import MUG, MUG_OPTIONS, mug_mesh, mug_object


def write(mesh: trimesh.Trimesh, path: Path) -> Path:
    data = mesh.export(file_type=path.suffix[1:])
    path.write_bytes(data.encode() if isinstance(data, str) else data)  # OBJ exports as text
    return path


def square_cup() -> trimesh.Trimesh:
    """A 4 x 4 x 3 cm open box (4 walls on a floor): concave, and cut by CoACD into ~5 slabs in well under 1 s."""
    profile = [[0, 0], [0.02, 0], [0.02, 0.03], [0.016, 0.03], [0.016, 0.004], [0, 0.004]]
    return trimesh.creation.revolve(profile, sections=4)


FAST = MeshOptions(resolution=500)
"""CoACD's coarser sampling: the square cup's 6 parts in ~1 s of CPU instead of ~2.5 s, the same fit."""


@pytest.fixture(scope="module")
def cup(tmp_path_factory) -> tuple[Path, Path, MeshObject]:
    """(mesh file, cache folder, object) of the square cup, decomposed once for the module."""
    root = tmp_path_factory.mktemp("cup")
    path, cache = write(square_cup(), root / "cup.stl"), root / "cache"
    return path, cache, mesh_object(path, "cup", FAST, cache)


def no_coacd(*args, **kwargs):
    raise AssertionError("CoACD ran although the parts were cached or the mesh is convex")


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply", ".glb"])
def test_a_box_is_scaled_placed_and_gets_its_analytic_mass_properties(tmp_path, suffix, monkeypatch):
    monkeypatch.setattr("coacd.run_coacd", no_coacd)
    box = trimesh.creation.box([0.04, 0.02, 0.01])
    box.apply_translation([0.01, 0.02, 0.03])  # the file's origin is off the box: the pipeline re-centres it
    obj = mesh_object(write(box, tmp_path / f"box{suffix}"), "box", MeshOptions(size=0.08, density=500.0),
                      tmp_path / "cache")
    a, b, c = 0.08, 0.04, 0.02  # STL and GLB store float32: compare to ~1e-5
    mass = 500.0 * a * b * c
    assert len(obj.parts) == 1 and obj.extents == pytest.approx((a, b, c), rel=1e-5)
    assert obj.mass == pytest.approx(mass, rel=1e-5)
    assert obj.center_of_mass == pytest.approx((0, 0, c / 2), rel=1e-5, abs=1e-7)
    want = mass / 12 * np.array([b * b + c * c, a * a + c * c, a * a + b * b, 0, 0, 0])
    assert np.allclose(obj.inertia, want, rtol=1e-4, atol=1e-12)
    assert obj.file_origin == pytest.approx((-0.02, -0.04, -0.05), rel=1e-5)  # scaled by 2, then centred
    assert obj.volume == pytest.approx(obj.parts_volume) == pytest.approx(obj.hull_volume)


def test_a_concave_mesh_is_split_into_parts_that_are_cached(cup, monkeypatch):
    path, cache, obj = cup
    assert solidity(square_cup()) < 0.5
    assert len(obj.parts) >= 5 and all(p.is_file() for p in obj.parts)  # a floor and 4 walls
    assert 1.0 <= obj.parts_volume / obj.volume < 1.05, "the parts over-fill the walls"
    monkeypatch.setattr("coacd.run_coacd", no_coacd)
    assert mesh_object(path, "cup", FAST, cache) == obj
    # Another option is another key; with solidity 0.1 the cup counts as convex: its hull, no CoACD.
    heavier = mesh_object(path, "cup", replace(FAST, density=2 * FAST.density, solidity=0.1), cache)
    assert heavier.mass == pytest.approx(2 * obj.mass) and len(heavier.parts) == 1
    assert sorted(p.name for p in cache.iterdir()) == sorted({obj.parts[0].parent.name,
                                                              heavier.parts[0].parent.name})  # no temp folder


def test_the_parts_compile_in_mujoco_and_rest_on_a_plane(cup):
    obj = cup[2]
    xml = (f'<mujoco><asset>{obj.asset_xml()}<material name="m"/></asset><worldbody>'
           f'<geom type="plane" size="1 1 0.1"/>{obj.body_xml("m")}</worldbody></mujoco>')
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    assert model.body("cup").mass[0] == pytest.approx(obj.mass)
    mujoco.mj_step(model, data, nstep=int(1.0 / model.opt.timestep))
    assert abs(data.body("cup").xpos[2]) < 1e-3 and np.linalg.norm(data.body("cup").xpos[:2]) < 1e-3


def test_bad_files_and_options_raise_naming_what_was_expected(tmp_path):
    with pytest.raises(MeshError, match=r"nothing\.stl: expected an existing file"):
        mesh_object(tmp_path / "nothing.stl", "x")
    with pytest.raises(MeshError, match=r"expected a suffix in .*got '\.dae'"):
        mesh_object(write(square_cup(), tmp_path / "cup.stl").rename(tmp_path / "cup.dae"), "x")
    with pytest.raises(MeshError, match=r"mesh option density: expected > 0, got -1"):
        mesh_object(tmp_path / "cup.dae", "x", MeshOptions(density=-1))
    (tmp_path / "junk.stl").write_bytes(b"solid nothing here")
    with pytest.raises(MeshError, match=r"junk\.stl: expected"):
        mesh_object(tmp_path / "junk.stl", "x", cache_dir=tmp_path / "cache")
    tube = trimesh.creation.revolve([[0.02, 0.0], [0.02, 0.03]], sections=8)  # a wall with no floor or lid
    with pytest.raises(MeshError, match=r"tube\.stl: expected a watertight mesh .* got 16 open edges after a repair"):
        mesh_object(write(tube, tmp_path / "tube.stl"), "x", cache_dir=tmp_path / "cache")


def test_a_one_triangle_hole_is_repaired_or_refused(tmp_path):
    box = trimesh.creation.box([0.02, 0.02, 0.02])
    holed = write(trimesh.Trimesh(box.vertices, box.faces[1:]), tmp_path / "holed.obj")
    with pytest.raises(MeshError, match=r"holed\.obj: expected a watertight mesh .* got 3 open edges$"):
        mesh_object(holed, "x", MeshOptions(repair=False), tmp_path / "cache")
    assert mesh_object(holed, "x", cache_dir=tmp_path / "cache").volume == pytest.approx(0.02 ** 3)


def test_the_mug_is_concave_and_its_parts_fill_about_its_volume():
    mesh = mug_mesh()
    assert mesh.is_volume and solidity(mesh) < 0.5
    mug = mug_object()  # CoACD once (~3-10 s), then the mesh cache
    assert len(mug.parts) > 8 and mug.hull_volume > 3 * mug.volume
    # The 16-sided wall's parts span a little more than their slab (measured 1.09 x the mesh's volume).
    assert 1.0 <= mug.parts_volume / mug.volume < 1.2
    assert mug.mass == pytest.approx(MUG_OPTIONS.density * mug.volume)
    assert mug.extents[2] == pytest.approx(MUG.height)


def test_the_mug_stands_still_on_the_table():
    task = tasks.make("marble-mug", image_size=16)
    try:
        task.reset(seed=0)
        start, quat = task.mug.pos(task.data), task.data.xquat[task.mug.body_id].copy()
        while task.data.time < 1.5:  # the arm holds still above the table
            task.step(np.zeros(4, np.float32))
        pos = task.mug.pos(task.data)
        assert abs(pos[2] - scene.TABLE_Z) < 1e-3, f"the mug sank or rose to z = {pos[2]:.4f}"
        assert np.linalg.norm(pos[:2] - start[:2]) < 1e-3, "the mug slid"
        assert abs(np.dot(task.data.xquat[task.mug.body_id], quat)) > np.cos(np.radians(0.5)), "the mug tilted"
        assert task.model.body_mass[task.mug.body_id] == pytest.approx(mug_object().mass)
    finally:
        task.close()
