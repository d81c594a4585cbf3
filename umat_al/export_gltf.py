"""A swatch as a glTF 2.0 asset: the material on a quad of the swatch's physical size, as CODE.gltf
(JSON, textures beside it) or CODE.glb (binary, textures inside), and its check by pygltflib.

The material is metallic-roughness with metallic 0, KHR_materials_ior η = ior(0.08) = 1.7888 and
KHR_materials_specular.  That extension defines (its spec, "Implementation"):

    dielectric_f0  = min(((η − 1)/(η + 1))² · specularColorFactor · specularColorTexture.rgb, 1)
                     · specularFactor · specularTexture.a
    dielectric_f90 = specularFactor · specularTexture.a

with specularColorTexture "encoded in sRGB" (its RGB decoded by the sRGB transfer function) and
specularTexture's alpha linear.  With η = 1.7888 the first factor is 0.08, so specularColorTexture
= sRGB(s) decodes to s and gives F0 = 0.08 s, every factor 1 and specularTexture absent (F90 = 1,
as in our Schlick term).  That texture is CODE_gltf_specularcolor.png; CODE_specular.png stays
linear for MaterialX, Mitsuba and `umat_al.mapio`.  glTF's normal textures are +Y up (OpenGL):
with DirectX normals elsewhere the asset reads CODE_gltf_normal.png.
"""

from __future__ import annotations

import base64
import json
import struct
from pathlib import Path
from typing import Any

import numpy as np

from umat_al import io
from umat_al.export_textures import (DESCRIPTIONS, GLTF_DESCRIPTIONS, SOFTWARE, SPECULAR_F0, BadExport, Encoding,
                                     Swatch, ior_of, size_m, texture_name)

#: KHR_materials_ior's η whose F0 is 0.08; KHR_materials_specular's specularColor = s scales it.
GLTF_IOR = float(ior_of(SPECULAR_F0))
#: The material's texture slots, in the order of the asset's images.
SLOTS = ("basecolor", "normal", "roughness", "specularcolor")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_GLB_MAGIC, _JSON_CHUNK, _BIN_CHUNK = 0x46546C67, 0x4E4F534A, 0x004E4942


def gltf_images(code: str, encoding: Encoding = Encoding()) -> dict[str, str]:
    """The file each slot reads: the shared textures, and the glTF-only ones where glTF needs its own."""
    return {"basecolor": texture_name(code, "basecolor"),
            "normal": texture_name(code, "normal" if encoding.normals == "opengl" else "gltf_normal"),
            "roughness": texture_name(code, "roughness"),
            "specularcolor": texture_name(code, "gltf_specularcolor")}


def _conventions(encoding: Encoding) -> dict[str, str]:
    return {"basecolor": DESCRIPTIONS["basecolor"],
            "normal": DESCRIPTIONS["normal"] if encoding.normals == "opengl" else GLTF_DESCRIPTIONS["gltf_normal"],
            "roughness": DESCRIPTIONS["roughness"], "specularcolor": GLTF_DESCRIPTIONS["gltf_specularcolor"]}


def _pad4(data: bytes, fill: bytes = b"\0") -> bytes:
    return data + fill * (-len(data) % 4)


def _quad(width: float, height: float) -> tuple[bytes, list[dict], list[dict]]:
    """A quad facing +Z, `width` x `height` metres, UV (0,0) at its top left as glTF's images:
    the buffer, its bufferViews and accessors (POSITION, NORMAL, TANGENT, TEXCOORD_0, indices)."""
    w, h = width / 2, height / 2
    columns = {"POSITION": ([[-w, -h, 0], [w, -h, 0], [w, h, 0], [-w, h, 0]], "VEC3"),
               "NORMAL": ([[0, 0, 1]] * 4, "VEC3"), "TANGENT": ([[1, 0, 0, 1]] * 4, "VEC4"),
               "TEXCOORD_0": ([[0, 1], [1, 1], [1, 0], [0, 0]], "VEC2")}
    data, views, accessors = b"", [], []
    for rows, kind in columns.values():
        arr = np.asarray(rows, dtype="<f4")
        views.append({"buffer": 0, "byteOffset": len(data), "byteLength": arr.nbytes, "target": 34962})
        accessors.append({"bufferView": len(views) - 1, "componentType": 5126, "count": len(arr), "type": kind,
                          "min": arr.min(axis=0).tolist(), "max": arr.max(axis=0).tolist()})
        data += arr.tobytes()
    indices = struct.pack("<6H", 0, 1, 2, 0, 2, 3)
    views.append({"buffer": 0, "byteOffset": len(data), "byteLength": len(indices), "target": 34963})
    accessors.append({"bufferView": len(views) - 1, "componentType": 5123, "count": 6, "type": "SCALAR"})
    return data + indices, views, accessors


def _asset(swatch: Swatch, encoding: Encoding, embedded: dict[str, bytes] | None) -> tuple[dict[str, Any], bytes]:
    """(the glTF JSON, its buffer): images by file name beside it, or (`embedded`, PNG bytes by
    slot) in the buffer's bufferViews, for a .glb."""
    code = swatch.code
    data, views, accessors = _quad(*size_m(swatch))
    texture = {slot: {"index": i} for i, slot in enumerate(SLOTS)}
    material = {
        "name": code, "doubleSided": True,
        "pbrMetallicRoughness": {"baseColorTexture": texture["basecolor"], "baseColorFactor": [1, 1, 1, 1],
                                 "metallicFactor": 0.0, "roughnessFactor": 1.0,
                                 "metallicRoughnessTexture": texture["roughness"]},
        "normalTexture": {**texture["normal"], "scale": 1.0},
        "extensions": {"KHR_materials_ior": {"ior": GLTF_IOR},
                       "KHR_materials_specular": {"specularFactor": 1.0, "specularColorFactor": [1, 1, 1],
                                                  "specularColorTexture": texture["specularcolor"]}},
    }
    files = gltf_images(code, encoding)
    if embedded is None:
        images = [{"uri": files[slot], "mimeType": "image/png"} for slot in SLOTS]
    else:
        images = []
        for slot in SLOTS:
            data = _pad4(data)
            views.append({"buffer": 0, "byteOffset": len(data), "byteLength": len(embedded[slot])})
            images.append({"bufferView": len(views) - 1, "mimeType": "image/png", "name": files[slot]})
            data += embedded[slot]
        data = _pad4(data)
    buffer = {"byteLength": len(data)}
    if embedded is None:
        buffer["uri"] = "data:application/octet-stream;base64," + base64.b64encode(data).decode()
    doc = {
        "asset": {"version": "2.0", "generator": SOFTWARE,
                  "extras": {"conventions": {files[s]: words for s, words in _conventions(encoding).items()},
                             "textures": {"bits": encoding.bits, "normal_convention": "opengl"},
                             "source": swatch.source}},
        "extensionsUsed": ["KHR_materials_ior", "KHR_materials_specular"],
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": code}],
        "meshes": [{"name": code, "primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1, "TANGENT": 2,
                                                                 "TEXCOORD_0": 3}, "indices": 4, "material": 0}]}],
        "materials": [material],
        "textures": [{"source": i, "sampler": 0} for i in range(len(SLOTS))],
        "images": images,
        "samplers": [{"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497}],
        "buffers": [buffer], "bufferViews": views, "accessors": accessors,
    }
    return doc, data


def gltf_document(swatch: Swatch, encoding: Encoding = Encoding()) -> dict[str, Any]:
    """A glTF 2.0 asset: the material (metallicRoughness, KHR_materials_ior and _specular) on a quad,
    its images beside it, its buffer inline."""
    return _asset(swatch, encoding, None)[0]


def write_gltf(folder: Path, swatch: Swatch, encoding: Encoding = Encoding()) -> Path:
    """folder/CODE.gltf: `gltf_document` as JSON, written atomically."""
    path = folder / f"{swatch.code}.gltf"
    io.atomic_bytes(path, (json.dumps(gltf_document(swatch, encoding), indent=1) + "\n").encode())
    return path


def glb_bytes(doc: dict[str, Any], data: bytes) -> bytes:
    """A binary glTF: the 12-byte header, the JSON chunk (space-padded), the BIN chunk (zero-padded)."""
    text = _pad4(json.dumps(doc, separators=(",", ":")).encode(), b" ")
    data = _pad4(data)
    chunks = struct.pack("<II", len(text), _JSON_CHUNK) + text + struct.pack("<II", len(data), _BIN_CHUNK) + data
    return struct.pack("<III", _GLB_MAGIC, 2, 12 + len(chunks)) + chunks


def write_glb(folder: Path, swatch: Swatch, encoding: Encoding = Encoding()) -> Path:
    """folder/CODE.glb: the asset with its textures (the PNGs written beside it) inside, atomically."""
    files = gltf_images(swatch.code, encoding)
    path = folder / f"{swatch.code}.glb"
    io.atomic_bytes(path, glb_bytes(*_asset(swatch, encoding, {s: (folder / files[s]).read_bytes() for s in SLOTS})))
    return path


def check_gltf(path: str | Path) -> str | None:
    """Load a .gltf or .glb back with pygltflib and check its material and images; its version
    string, or None where pygltflib is not installed.  What it cannot load or find is BadExport."""
    try:
        import pygltflib
    except ImportError:
        return None
    path = Path(path)
    try:
        gltf = pygltflib.GLTF2().load(str(path))
    except Exception as e:  # pygltflib raises whatever its JSON or binary decoding meets
        raise BadExport(f"{path}: pygltflib cannot load it ({type(e).__name__}: {e})") from None
    if gltf is None or gltf.asset.version != "2.0" or len(gltf.materials) != 1:
        raise BadExport(f"{path}: pygltflib finds no glTF 2.0 asset with one material")
    blob = gltf.binary_blob()
    if path.suffix.lower() == ".glb":
        if not blob:
            raise BadExport(f"{path}: has no binary chunk")
        views = [gltf.bufferViews[img.bufferView] if img.bufferView is not None else None for img in gltf.images]
        bad = [str(i) for i, v in enumerate(views) if v is None or
               blob[v.byteOffset or 0:(v.byteOffset or 0) + v.byteLength][:8] != PNG_SIGNATURE]
        if bad:
            raise BadExport(f"{path}: images {', '.join(bad)} are not PNGs inside it")
    else:
        missing = [img.uri for img in gltf.images if not (img.uri and (path.parent / img.uri).is_file())]
        if missing:
            raise BadExport(f"{path}: images {', '.join(map(str, missing))} are not beside it")
    if len(blob or gltf.decode_data_uri(gltf.buffers[0].uri)) != gltf.buffers[0].byteLength:
        raise BadExport(f"{path}: its buffer does not hold {gltf.buffers[0].byteLength} bytes")
    return f"pygltflib {getattr(pygltflib, '__version__', '')}".strip()
