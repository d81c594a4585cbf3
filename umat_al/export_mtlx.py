"""A swatch as a MaterialX document: standard_surface (MaterialX 1.39) fed by a node graph of its
textures (`umat_al.export_textures`), and its check by MaterialX itself where installed.

specular_IOR is computed per pixel from the linear specular texture (F0 = 0.08 s, η = (1 + √F0) /
(1 − √F0)); a DirectX normal texture has its green channel flipped back in the graph (g -> 1 − g)
before MaterialX's `normalmap`, which reads +Y up its V-up texture space.
"""

from __future__ import annotations

import re
from pathlib import Path
from xml.etree import ElementTree as ET

from umat_al import io
from umat_al.export_textures import SPECULAR_F0, BadExport, Encoding, Swatch, texture_name


def _node(parent: ET.Element, tag: str, name: str, kind: str, **inputs: tuple[str, str]) -> ET.Element:
    """<tag name= type=> with <input name= type= value=|nodename=> children; a value "@x" links node x."""
    el = ET.SubElement(parent, tag, name=name, type=kind)
    for key, (ty, value) in inputs.items():
        attrs = {"nodename": value[1:]} if value.startswith("@") else {"value": value}
        ET.SubElement(el, "input", name=key, type=ty, **attrs)
    return el


def mtlx_name(code: str) -> str:
    """A code as a MaterialX element name, which holds letters, digits and '_' only."""
    return re.sub(r"[^A-Za-z0-9_]", "_", code)


def mtlx_document(swatch: Swatch, encoding: Encoding = Encoding()) -> ET.ElementTree:
    """standard_surface (MaterialX 1.39) fed by a node graph of the swatch's four textures."""
    code, name = swatch.code, mtlx_name(swatch.code)
    root = ET.Element("materialx", version="1.39", colorspace="lin_rec709")
    graph = ET.SubElement(root, "nodegraph", name=f"NG_{name}")
    base = _node(graph, "image", "basecolor", "color3", file=("filename", texture_name(code, "basecolor")))
    base.find("input").set("colorspace", "srgb_texture")
    _node(graph, "image", "roughness", "float", file=("filename", texture_name(code, "roughness")))
    _node(graph, "image", "specular", "float", file=("filename", texture_name(code, "specular")))
    _node(graph, "image", "normal_texture", "vector3", file=("filename", texture_name(code, "normal")))
    encoded = "@normal_texture"
    if encoding.normals == "directx":  # (r, g, b) -> (r, 1 − g, b): the OpenGL encoding normalmap reads
        _node(graph, "multiply", "normal_flip_y", "vector3", in1=("vector3", encoded), in2=("vector3", "1, -1, 1"))
        _node(graph, "add", "normal_opengl", "vector3", in1=("vector3", "@normal_flip_y"), in2=("vector3", "0, 1, 0"))
        encoded = "@normal_opengl"
    _node(graph, "normalmap", "normal", "vector3", **{"in": ("vector3", encoded)})
    _node(graph, "multiply", "f0", "float", in1=("float", "@specular"), in2=("float", repr(SPECULAR_F0)))
    _node(graph, "sqrt", "sqrt_f0", "float", **{"in": ("float", "@f0")})
    _node(graph, "add", "ior_above", "float", in1=("float", "1.0"), in2=("float", "@sqrt_f0"))
    _node(graph, "subtract", "ior_below", "float", in1=("float", "1.0"), in2=("float", "@sqrt_f0"))
    _node(graph, "divide", "ior", "float", in1=("float", "@ior_above"), in2=("float", "@ior_below"))
    outputs = {"base_color_out": ("color3", "basecolor"), "roughness_out": ("float", "roughness"),
               "ior_out": ("float", "ior"), "normal_out": ("vector3", "normal")}
    for out, (ty, node) in outputs.items():
        ET.SubElement(graph, "output", name=out, type=ty, nodename=node)
    shader = _node(root, "standard_surface", f"SR_{name}", "surfaceshader", base=("float", "1.0"),
                   metalness=("float", "0.0"), specular=("float", "1.0"), specular_color=("color3", "1, 1, 1"))
    for key, (ty, out) in {"base_color": ("color3", "base_color_out"), "specular_roughness": ("float", "roughness_out"),
                           "specular_IOR": ("float", "ior_out"), "normal": ("vector3", "normal_out")}.items():
        ET.SubElement(shader, "input", name=key, type=ty, nodegraph=f"NG_{name}", output=out)
    material = ET.SubElement(root, "surfacematerial", name=f"M_{name}", type="material")
    ET.SubElement(material, "input", name="surfaceshader", type="surfaceshader", nodename=f"SR_{name}")
    ET.indent(root)
    return ET.ElementTree(root)


def write_mtlx(folder: Path, swatch: Swatch, encoding: Encoding = Encoding()) -> Path:
    """folder/CODE.mtlx: `mtlx_document`, written atomically."""
    path = folder / f"{swatch.code}.mtlx"
    tree = mtlx_document(swatch, encoding)
    io.atomic(path, lambda tmp: tree.write(tmp, encoding="utf-8", xml_declaration=True))
    return path


def check_mtlx(path: str | Path) -> str | None:
    """Validate a .mtlx with MaterialX against its standard libraries; its version string, or None
    where MaterialX is not installed.  A document it refuses is BadExport."""
    try:
        import MaterialX as mx
    except ImportError:
        return None
    doc = mx.createDocument()
    try:
        mx.readFromXmlFile(doc, str(path))
    except mx.Exception as e:
        raise BadExport(f"{path}: MaterialX cannot read it ({e})") from None
    stdlib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), stdlib)
    doc.importLibrary(stdlib)
    valid, message = doc.validate()
    if not valid:
        raise BadExport(f"{path}: MaterialX {mx.getVersionString()} says it is invalid: {message.strip()}")
    return f"MaterialX {mx.getVersionString()}"
