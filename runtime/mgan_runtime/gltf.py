"""glTF 2.0 export of a material: a square quad of the sample's physical size with its maps.

The material model maps onto glTF's metallic-roughness core plus two extensions:

* ``baseColorTexture`` = diffuse albedo (sRGB-encoded, as glTF requires for colour textures);
* ``metallicRoughnessTexture``: G = roughness rho, linear (glTF's perceptual roughness, alpha =
  rho^2 in both), B = metalness = 0; ``metallicFactor`` 0;
* ``KHR_materials_specular`` with ``specularColorTexture`` = specular albedo F0 (sRGB-encoded)
  and ``KHR_materials_ior`` with ``ior = 0``: glTF's dielectric F0 = ((ior - 1) / (ior + 1))^2
  then equals 1, so F0 = the specular colour exactly;
* ``normalTexture``: (n + 1) / 2, linear, OpenGL convention (+Y up, glTF's), with tangents
  along +U.

The quad lies in the XY plane facing +Z (glTF is Y-up: stand it up or rotate it in a viewer),
``image_size`` cm wide (glTF units are metres), texture row 0 at +Y.
"""

from __future__ import annotations

import base64
import os
from pathlib import Path

import numpy as np

from .fileio import write_image, write_json
from .maps import FULL_RANGE, Clamps, check_maps, clamp, decode, linear_to_srgb, normal_to_rgb
from .seams import seam_scores


def material_textures(maps: np.ndarray, clamps: Clamps | None = FULL_RANGE) -> dict:
    """The four glTF textures, float32 ``[3, H, W]`` in [0, 1], already encoded."""
    t = check_maps(maps).reshape(9, *np.shape(maps)[-2:])
    d = decode(t, clamps)
    mr = np.zeros_like(d.albedo)
    mr[0] = 1.0                      # R: occlusion (unused here), 1
    mr[1] = d.roughness[0]           # G: roughness, linear
    mr[2] = 0.0                      # B: metalness
    return {
        "basecolor.png": linear_to_srgb(d.albedo),
        "metallic_roughness.png": mr,
        "normal.png": normal_to_rgb(d.normal),
        "specular_color.png": linear_to_srgb(d.specular),
    }


def _quad_buffer(size_m: float) -> tuple[bytes, dict]:
    h = size_m / 2.0
    pos = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
    nrm = np.tile(np.array([0, 0, 1], np.float32), (4, 1))
    tan = np.tile(np.array([1, 0, 0, 1], np.float32), (4, 1))
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)
    idx = np.array([0, 1, 2, 0, 2, 3], np.uint16)
    chunks = [pos.tobytes(), nrm.tobytes(), tan.tobytes(), uv.tobytes(), idx.tobytes()]
    offsets = np.cumsum([0] + [len(c) for c in chunks]).tolist()
    data = b"".join(chunks)
    data += b"\0" * (-len(data) % 4)
    views = [{"buffer": 0, "byteOffset": offsets[i], "byteLength": len(chunks[i]),
              "target": 34962 if i < 4 else 34963} for i in range(5)]
    accessors = [
        {"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3",
         "min": pos.min(0).tolist(), "max": pos.max(0).tolist()},
        {"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC3"},
        {"bufferView": 2, "componentType": 5126, "count": 4, "type": "VEC4"},
        {"bufferView": 3, "componentType": 5126, "count": 4, "type": "VEC2"},
        {"bufferView": 4, "componentType": 5123, "count": 6, "type": "SCALAR"},
    ]
    return data, {"bufferViews": views, "accessors": accessors}


def write_gltf(out_dir: str | os.PathLike, maps: np.ndarray, image_size: float,
               name: str = "material", clamps: Clamps | None = FULL_RANGE) -> Path:
    """Write ``<name>.gltf`` (embedded geometry buffer) and its four PNG textures.

    Args:
        out_dir: folder to write into.
        maps: ``[9, H, W]`` or ``[1, 9, H, W]`` in [-1, 1].
        image_size: width of the sample, cm.
        name: file stem and material name.

    Returns:
        path of the ``.gltf`` file.

    The samplers repeat (REPEAT, the glTF default, written out); the material's ``extras``
    say whether the maps tile (``"tileable"``: every map's seam score at most
    :data:`mgan_runtime.seams.TILEABLE_SCORE`) with the largest score (``"seam_score"``).
    """
    out = Path(out_dir)
    seams = seam_scores(clamp(maps[0] if np.ndim(maps) == 4 else maps,
                              clamps or FULL_RANGE), render=False)
    tex = material_textures(maps, clamps)
    for fname, img in tex.items():
        write_image(out / fname, img)
    data, geo = _quad_buffer(float(image_size) / 100.0)
    images = [{"uri": f, "mimeType": "image/png"} for f in tex]
    gltf = {
        "asset": {"version": "2.0", "generator": "MaterialGAN toolkit (mgan-render --gltf)"},
        "extensionsUsed": ["KHR_materials_specular", "KHR_materials_ior"],
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": name}],
        "meshes": [{"name": name, "primitives": [{
            "attributes": {"POSITION": 0, "NORMAL": 1, "TANGENT": 2, "TEXCOORD_0": 3},
            "indices": 4, "material": 0}]}],
        "materials": [{
            "name": name,
            "pbrMetallicRoughness": {
                "baseColorTexture": {"index": 0},
                "metallicFactor": 0.0,
                "roughnessFactor": 1.0,
                "metallicRoughnessTexture": {"index": 1},
            },
            "normalTexture": {"index": 2},
            "extensions": {
                "KHR_materials_specular": {"specularFactor": 1.0,
                                           "specularColorFactor": [1.0, 1.0, 1.0],
                                           "specularColorTexture": {"index": 3}},
                "KHR_materials_ior": {"ior": 0.0},
            },
            "extras": {"tileable": bool(seams["tileable"]) if seams["tileable"] is not None
                       else True, "seam_score": seams["max"]},
        }],
        "textures": [{"source": i, "sampler": 0} for i in range(4)],
        "images": images,
        "samplers": [{"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497}],
        "buffers": [{"byteLength": len(data), "uri": "data:application/octet-stream;base64,"
                     + base64.b64encode(data).decode("ascii")}],
        **geo,
    }
    path = out / f"{name}.gltf"
    write_json(path, gltf)
    return path

