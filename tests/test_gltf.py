"""glTF export: textures carry the decoded maps; the Khronos validator accepts the file."""

import json
import os
import shutil
import subprocess

import numpy as np
import pytest

from mgan_runtime.fileio import read_image
from mgan_runtime.gltf import write_gltf
from mgan_runtime.maps import FULL_RANGE, decode, srgb_to_linear

from helpers import REPO, random_maps

NODE_MODULES = [REPO / ".ci" / "npm" / "node_modules", REPO / "node_modules"]


def validator_node_path():
    for p in [os.environ.get("MGAN_GLTF_VALIDATOR_NODE_PATH", "")] + list(map(str, NODE_MODULES)):
        if p and os.path.isdir(os.path.join(p, "gltf-validator")):
            return p
    return None


def test_textures_encode_the_maps(tmp_path, rng):
    maps = random_maps(rng, 1, 16)[0]
    path = write_gltf(tmp_path, maps, 6.848)
    g = json.loads(path.read_text())
    mat = g["materials"][0]
    assert mat["extensions"]["KHR_materials_ior"]["ior"] == 0.0
    assert mat["pbrMetallicRoughness"]["metallicFactor"] == 0.0
    d = decode(maps, FULL_RANGE)
    mr = read_image(tmp_path / "metallic_roughness.png")
    np.testing.assert_allclose(mr[1], d.roughness[0], atol=1 / 255)
    np.testing.assert_allclose(mr[2], 0)
    spec = srgb_to_linear(read_image(tmp_path / "specular_color.png"))
    np.testing.assert_allclose(spec, d.specular, atol=0.01)
    base = srgb_to_linear(read_image(tmp_path / "basecolor.png"))
    np.testing.assert_allclose(base, d.albedo, atol=0.01)
    pos = g["accessors"][0]
    assert pos["max"][0] - pos["min"][0] == pytest.approx(0.06848)


def test_khronos_validator_accepts_the_file(tmp_path, rng):
    node = shutil.which("node")
    node_path = validator_node_path()
    if node is None or node_path is None:
        if os.environ.get("MGAN_REQUIRE_GLTF_VALIDATOR") == "1":
            pytest.fail("the glTF validator is required here (node + npm gltf-validator)")
        pytest.skip("node or the npm gltf-validator package is not installed "
                    "(.ci/run installs it into .ci/npm)")
    path = write_gltf(tmp_path, random_maps(rng, 1, 32)[0], 10.0, name="sample")
    out = subprocess.run([node, str(REPO / "tests" / "gltf_validate.js"), str(path)],
                         capture_output=True, text=True, env={**os.environ, "NODE_PATH": node_path},
                         timeout=120)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    issues = report["issues"]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]
    assert report["info"]["materialCount"] == 1
    assert "KHR_materials_specular" in report["info"]["extensionsUsed"]
