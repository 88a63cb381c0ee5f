"""Objects from mesh files (OBJ, STL, GLB, PLY): convex parts, mass and inertia for MuJoCo, through trimesh and CoACD.

MuJoCo collides a mesh geom as its convex hull, so a concave object (a mug) would collide as a filled lump; that is
why the cup is built of boxes (docs/design.md sec. 2). `mesh_object(path, name, options)` instead:
1. loads the file (a GLB scene is merged into one mesh), scales it so its largest extent is `options.size` metres
   and puts its origin at the centre of its bounding box's bottom face, so the body rests on the table at z = 0;
2. checks that it is watertight, since volume, mass and inertia are only defined for a closed surface: with
   `options.repair` it first merges duplicate vertices, fills small holes and fixes the winding, then raises
   `MeshError` with the number of open edges if the surface is still not closed;
3. computes mass, centre of mass and inertia from the closed mesh and `options.density`;
4. if it is concave (volume below `options.solidity` x its convex hull's), splits it into convex parts with CoACD,
   else keeps its convex hull as the only part;
5. writes each part as a binary STL, with a manifest, to a cache folder named by the file's hash and the options
   (`$PPSMM_CACHE_DIR/meshes` or `~/.cache/ppsmm/meshes`), atomically: a later call (or a spawned env worker)
   reads the folder back instead of running CoACD again.
`MeshObject.asset_xml()` and `.body_xml(material)` are the MJCF snippets a task's `build_bodies` returns.
trimesh and coacd are imported inside the functions, so importing `tasks` does not load them.
"""
from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
from dataclasses import asdict, dataclass
from importlib.metadata import version
from pathlib import Path
from typing import TYPE_CHECKING
from xml.sax.saxutils import quoteattr

import numpy as np

from ppsmm.checkpoint import atomic_write_bytes, cache_root

if TYPE_CHECKING:
    import trimesh

MESH_SUFFIXES = (".obj", ".stl", ".glb", ".ply")
"""self-contained formats: the cache key hashes the file alone (a .gltf's geometry lives in other files)."""
CACHE_FORMAT = 1
"""bumped when the cache folder's layout or the pipeline's output changes, so old folders are not read."""
MIN_PART_VOLUME = 1e-9
"""m^3 (1 mm^3): CoACD can return sliver hulls; MuJoCo refuses a mesh of (near) zero volume, and a sliver adds
nothing to the collision shape."""


class MeshError(ValueError):
    """A mesh file that cannot become a MuJoCo object; the message names the file, what was expected and got."""


@dataclass(frozen=True)
class MeshOptions:
    """How a mesh file becomes an object. Every field is part of the cache key."""

    size: float = 0.0
    """largest extent of the bounding box after scaling (m); 0 keeps the file's units, read as metres."""
    density: float = 1000.0
    """kg/m^3; mass and inertia follow from it and the mesh's volume."""
    solidity: float = 0.95
    """below this ratio of mesh volume to convex-hull volume the mesh counts as concave and is decomposed."""
    threshold: float = 0.05
    """CoACD's concavity threshold (its default): lower gives more, tighter parts (the mug at 0.03: 59 parts
    filling 1.02 x its volume, in ~10x the time)."""
    max_parts: int = -1
    """CoACD's `max_convex_hull` (-1: no limit). A cap merges parts afterwards: on the mug, 16 instead of ~25
    parts took twice as long and over-filled the walls more (1.19 x the mesh's volume instead of 1.11 x)."""
    resolution: int = 2000
    """CoACD's surface sampling for its concavity measure (its default); 500 runs ~3x faster on small meshes."""
    repair: bool = True
    """try to close a non-watertight mesh (merge vertices, fill holes, fix winding) before giving up."""

    def validate(self) -> None:
        checks = {"size": self.size >= 0, "density": self.density > 0, "solidity": 0 < self.solidity <= 1,
                  "threshold": self.threshold > 0, "max_parts": self.max_parts == -1 or self.max_parts >= 1,
                  "resolution": self.resolution >= 1}
        expected = {"size": ">= 0", "density": "> 0", "solidity": "in (0, 1]", "threshold": "> 0",
                    "max_parts": "-1 or >= 1", "resolution": ">= 1"}
        for key, ok in checks.items():
            if not ok:
                raise MeshError(f"mesh option {key}: expected {expected[key]}, got {getattr(self, key)!r}")


@dataclass(frozen=True)
class MeshObject:
    """A processed mesh: its convex part files and mass properties, in the body frame (origin: bottom centre)."""

    name: str
    parts: tuple[Path, ...]
    """binary STL files, one convex part each."""
    mass: float
    center_of_mass: tuple[float, float, float]
    inertia: tuple[float, float, float, float, float, float]
    """about the centre of mass, body axes: MJCF `fullinertia` order (Ixx, Iyy, Izz, Ixy, Ixz, Iyz), kg m^2."""
    volume: float
    """of the mesh (m^3)."""
    hull_volume: float
    """of the mesh's convex hull (m^3): what MuJoCo would collide with if the mesh were one geom."""
    parts_volume: float
    """sum over the convex parts (m^3): close to `volume` when the decomposition is tight."""
    extents: tuple[float, float, float]
    """bounding box size (m)."""
    footprint: float
    """largest horizontal distance of a vertex from the origin (m): the radius a layout must keep clear."""
    file_origin: tuple[float, float, float]
    """where the file's own origin lies in the body frame after scaling (m), e.g. a generated mug's axis."""

    def asset_xml(self) -> str:
        """`<mesh>` assets for the scene's `<asset>` block, one a part, named `{name}_part{i}`."""
        return "".join(f'<mesh name="{self.name}_part{i}" file={quoteattr(str(path))}/>'
                       for i, path in enumerate(self.parts))

    def body_xml(self, material: str, friction: str = "1.0 0.01 0.001") -> str:
        """A free body `{name}` (joint `{name}_joint`) whose inertia is the mesh's and whose geoms are its parts.

        The explicit `<inertial>` makes MuJoCo use the whole mesh's mass properties, not the sum over the parts'
        hulls, which overlap and over-fill the concavities.
        """
        com = " ".join(f"{v:.9g}" for v in self.center_of_mass)
        inertia = " ".join(f"{v:.9g}" for v in self.inertia)
        geoms = "".join(f'<geom name="{self.name}_part{i}" type="mesh" mesh="{self.name}_part{i}" '
                        f'material="{material}" condim="4" friction="{friction}"/>' for i in range(len(self.parts)))
        return (f'<body name="{self.name}" pos="0 0 0"><freejoint name="{self.name}_joint"/>'
                f'<inertial pos="{com}" mass="{self.mass:.9g}" fullinertia="{inertia}"/>{geoms}</body>')


def mesh_cache_dir() -> Path:
    """`$PPSMM_CACHE_DIR/meshes`, else `~/.cache/ppsmm/meshes` (the same root as the feature caches' fallback)."""
    return cache_root() / "meshes"


def mesh_object(path: str | Path, name: str, options: MeshOptions = MeshOptions(),
                cache_dir: Path | None = None) -> MeshObject:
    """The object made of mesh file `path` (see the module docstring), from the cache when it was made before."""
    path = Path(path)
    options.validate()
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshError(f"mesh file {path}: expected a suffix in {MESH_SUFFIXES}, got {path.suffix!r}")
    if not path.is_file():
        raise MeshError(f"mesh file {path}: expected an existing file, got none")
    folder = (cache_dir or mesh_cache_dir()) / f"{path.stem}-{cache_key(path.read_bytes(), options)}"
    if not (folder / "manifest.json").is_file():
        _publish(folder, build_parts(load_mesh(path, options), options))
    return _read(folder, name)


def cache_key(data: bytes, options: MeshOptions) -> str:
    """16 hex digits over the file's bytes, the options and the versions of the tools that shape the output."""
    recipe = json.dumps({"options": asdict(options), "format": CACHE_FORMAT, "trimesh": version("trimesh"),
                         "coacd": version("coacd")}, sort_keys=True)
    return hashlib.sha256(data + recipe.encode()).hexdigest()[:16]


def load_mesh(path: Path, options: MeshOptions) -> "trimesh.Trimesh":
    """The file's mesh, scaled to `options.size` with its origin at its bottom centre, checked to be closed."""
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh", process=True)
    except Exception as err:  # trimesh raises many types (ValueError, KeyError, struct.error) for a bad file
        raise MeshError(f"mesh file {path}: expected a readable mesh, got {type(err).__name__}: {err}") from err
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MeshError(f"mesh file {path}: expected triangles, got an empty mesh")
    _make_closed(mesh, path, options.repair)
    if options.size:
        mesh.apply_scale(options.size / float(mesh.extents.max()))
    lo, hi = mesh.bounds
    shift = [-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]]
    mesh.apply_translation(shift)
    mesh.metadata["file_origin"] = [float(v) for v in shift]  # where the file's (0, 0, 0) lies now
    return mesh


def _make_closed(mesh: "trimesh.Trimesh", path: Path, repair: bool) -> None:
    """Check (and with `repair`, try to make) `mesh` a closed, consistently wound surface of positive volume."""
    import trimesh

    if repair and not mesh.is_volume:
        mesh.merge_vertices()
        trimesh.repair.fill_holes(mesh)  # closes one-triangle and one-quad holes only (trimesh 5.2)
        trimesh.repair.fix_winding(mesh)
        trimesh.repair.fix_inversion(mesh)  # inside-out (negative volume) after the winding fix
    if not mesh.is_watertight:
        open_edges = len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1))
        tried = " after a repair attempt (merged vertices, filled holes, fixed winding)" if repair else ""
        raise MeshError(f"mesh file {path}: expected a watertight mesh (a closed surface, needed for its volume "
                        f"and inertia), got {open_edges} open edges{tried}")
    if not mesh.is_volume:
        raise MeshError(f"mesh file {path}: expected a consistently wound closed surface of positive volume, got "
                        f"winding consistent={mesh.is_winding_consistent}, volume={mesh.volume:.3g} m^3")


def convex_parts(mesh: "trimesh.Trimesh", options: MeshOptions) -> list["trimesh.Trimesh"]:
    """Convex pieces covering `mesh`: its hull when it is (nearly) convex, else CoACD's parts (slivers dropped)."""
    if solidity(mesh) >= options.solidity:
        return [mesh.convex_hull]
    import coacd
    import trimesh

    coacd.set_log_level("error")
    # The mesh is already checked watertight, so CoACD's manifold pre-pass (a voxel remesh) is skipped: it took
    # ~10x the decomposition's time on a 32-sided mug and loosened the fit (parts 1.44 x the mesh's volume, not
    # 1.15 x).
    pieces = coacd.run_coacd(coacd.Mesh(mesh.vertices, mesh.faces), threshold=options.threshold,
                             max_convex_hull=options.max_parts, resolution=options.resolution,
                             preprocess_mode="off", seed=0)
    parts = [trimesh.Trimesh(v, f).convex_hull for v, f in pieces]
    return [p for p in parts if p.volume > MIN_PART_VOLUME]


def build_parts(mesh: "trimesh.Trimesh", options: MeshOptions) -> dict:
    """The manifest (mass properties, volumes) and the parts' STL bytes of a closed, placed mesh."""
    parts = convex_parts(mesh, options)
    mesh.density = options.density
    i = mesh.moment_inertia  # (3, 3) about the centre of mass, mesh axes
    manifest = {"mass": float(mesh.mass), "center_of_mass": [float(v) for v in mesh.center_mass],
                "inertia": [float(i[0, 0]), float(i[1, 1]), float(i[2, 2]), float(i[0, 1]), float(i[0, 2]),
                            float(i[1, 2])],
                "volume": float(mesh.volume), "hull_volume": float(mesh.convex_hull.volume),
                "parts_volume": float(sum(p.volume for p in parts)), "extents": [float(v) for v in mesh.extents],
                "footprint": float(np.linalg.norm(mesh.vertices[:, :2], axis=1).max()),
                "file_origin": mesh.metadata.get("file_origin", [0.0, 0.0, 0.0]),
                "parts": [f"part{k:03d}.stl" for k in range(len(parts))], "options": asdict(options)}
    return {"manifest": manifest, "files": {f"part{k:03d}.stl": p.export(file_type="stl") for k, p in
                                            enumerate(parts)}}


def _publish(folder: Path, built: dict) -> None:
    """Write the parts and the manifest into a temporary folder beside `folder`, then rename it into place: a
    reader sees either no folder or a complete one. When another process published first, its folder is kept."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.parent / f".{folder.name}.{secrets.token_hex(6)}.tmp"
    tmp.mkdir()
    try:
        files = {**built["files"], "manifest.json": (json.dumps(built["manifest"], indent=2) + "\n").encode()}
        for name, data in files.items():
            atomic_write_bytes(tmp / name, data)  # fsynced, so the renamed folder never holds a torn file
        try:
            os.rename(tmp, folder)
        except OSError:  # the folder exists: a concurrent build of the same key won (same inputs, same output)
            if not (folder / "manifest.json").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _read(folder: Path, name: str) -> MeshObject:
    m = json.loads((folder / "manifest.json").read_text())
    return MeshObject(name=name, parts=tuple(folder / p for p in m["parts"]), mass=m["mass"],
                      center_of_mass=tuple(m["center_of_mass"]), inertia=tuple(m["inertia"]), volume=m["volume"],
                      hull_volume=m["hull_volume"], parts_volume=m["parts_volume"], extents=tuple(m["extents"]),
                      footprint=m["footprint"], file_origin=tuple(m["file_origin"]))


def solidity(mesh: "trimesh.Trimesh") -> float:
    """Mesh volume over its convex hull's: 1 for a convex mesh, well below for a mug or a cup."""
    return float(mesh.volume / mesh.convex_hull.volume)


__all__ = ["MeshError", "MeshObject", "MeshOptions", "build_parts", "cache_key", "convex_parts", "load_mesh",
           "mesh_cache_dir", "mesh_object", "solidity"]
