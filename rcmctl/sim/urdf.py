"""URDF preparation for MuJoCo's URDF importer.

MuJoCo reads URDF but (i) drops directories from mesh file names unless told
otherwise, (ii) does not resolve `package://` URIs and (iii) reads STL, OBJ and
MSH meshes only (example-robot-data's Panda visuals are COLLADA .dae). We
therefore keep the <collision> geometry only (the geometry the controller's
collision limits use too), resolve every mesh path to an absolute file, and add
a <mujoco><compiler .../></mujoco> block that keeps paths and static bodies.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

from rcmctl.errors import SimError, UrdfError

MESH_FORMATS = (".stl", ".obj", ".msh")


def resolve_mesh(filename: str, urdf_dir: Path, package_dirs: Sequence[Path]) -> Path:
    """Absolute path of a URDF mesh reference (`package://...`, `file://...` or relative)."""
    if filename.startswith("package://"):
        rel = filename[len("package://") :]
        candidates = [Path(d) / rel for d in package_dirs]
        # ROS convention: package://<pkg>/<path> with <pkg> a folder inside a package dir
        pkg, _, rest = rel.partition("/")
        candidates += [Path(d) / pkg / rest for d in package_dirs]
    elif filename.startswith("file://"):
        candidates = [Path(filename[len("file://") :])]
    else:
        p = Path(filename)
        candidates = [p if p.is_absolute() else urdf_dir / p]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    raise UrdfError(
        f"mesh {filename!r} not found; looked in {[str(c) for c in candidates]} "
        "(add the folder holding the package to robot.package_dirs)"
    )


def mujoco_urdf(urdf_path: Path, package_dirs: Sequence[Path]) -> str:
    """URDF text ready for `mujoco.MjSpec.from_string`: collision geometry, absolute meshes.

    Raises:
        UrdfError: the URDF cannot be parsed or a mesh is missing.
        SimError: a collision mesh has a format MuJoCo cannot read.
    """
    try:
        root = ET.parse(urdf_path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise UrdfError(f"cannot parse URDF {str(urdf_path)!r}: {exc}") from exc
    urdf_dir = Path(urdf_path).resolve().parent
    for link in root.findall("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
        for collision in link.findall("collision"):
            for mesh in collision.iter("mesh"):
                path = resolve_mesh(mesh.get("filename", ""), urdf_dir, package_dirs)
                if path.suffix.lower() not in MESH_FORMATS:
                    raise SimError(
                        f"link {link.get('name')!r}: collision mesh {str(path)!r} has format "
                        f"{path.suffix!r}; MuJoCo reads {list(MESH_FORMATS)} (convert it, or use "
                        "primitive collision shapes)"
                    )
                mesh.set("filename", str(path))
    for old in root.findall("mujoco"):
        root.remove(old)
    ext = ET.SubElement(root, "mujoco")
    ET.SubElement(
        ext,
        "compiler",
        strippath="false",
        fusestatic="false",
        discardvisual="false",
        balanceinertia="true",
    )
    return ET.tostring(root, encoding="unicode")
