"""glTF 2.0 and MaterialX export: document structure, texture values, geometry, atomic writes."""

from __future__ import annotations

import base64
import json
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import MaterialX as mx
import numpy as np
import pytest
import torch

from matview.core import export
from matview.core.export import export_gltf, export_material, export_materialx, linear_to_srgb
from matview.core.io import MaterialError, read_image
from matview.core.maps import metal_rough_to_diffuse_specular

H, W = 32, 48
COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
BYTES = {5126: 4, 5123: 2, 5125: 4}


def uniform_svbrdf(diffuse, specular, roughness, normal=(0.0, 0.0, 1.0), size=(H, W)) -> torch.Tensor:
    values = torch.tensor([*diffuse, *specular, roughness, *normal], dtype=torch.float32)
    return values.view(10, 1, 1).expand(10, *size).clone()


@pytest.fixture
def mixed() -> torch.Tensor:
    """Left half a dielectric (F0 0.04), right half a metal as the reference converts metal-rough;
    a normal tilted towards +x and the image top everywhere; roughness a horizontal ramp."""
    base = torch.tensor([0.8, 0.5, 0.2]).view(3, 1, 1).expand(3, H, W)
    metallic = torch.zeros(1, H, W)
    metallic[:, :, W // 2 :] = 1.0
    diffuse, specular = metal_rough_to_diffuse_specular(base, metallic)
    roughness = torch.linspace(0.1, 0.9, W).view(1, 1, W).expand(1, H, W)
    normal = torch.nn.functional.normalize(torch.tensor([0.3, 0.2, 1.0]), dim=0).view(3, 1, 1).expand(3, H, W)
    return torch.cat([diffuse, specular, roughness, normal]).contiguous()


def test_srgb_curve_known_values():
    linear = torch.tensor([0.0, 0.0031308, 0.21404114, 0.5, 1.0, 2.0, -1.0])
    expected = torch.tensor([0.0, 0.04045, 0.5, 0.7353570, 1.0, 1.0, 0.0])
    torch.testing.assert_close(linear_to_srgb(linear), expected, atol=2e-6, rtol=0)


def check_gltf_structure(path: Path) -> dict:
    """Check what glTF 2.0 requires of the JSON and that every index and byte range is valid."""
    doc = json.loads(path.read_text())
    assert doc["asset"]["version"] == "2.0"
    assert 0 <= doc["scene"] < len(doc["scenes"])
    for scene in doc["scenes"]:
        assert all(0 <= n < len(doc["nodes"]) for n in scene["nodes"])
    assert all(0 <= node["mesh"] < len(doc["meshes"]) for node in doc["nodes"])
    buffers = []
    for buffer in doc["buffers"]:
        prefix = "data:application/octet-stream;base64,"
        assert buffer["uri"].startswith(prefix)
        data = base64.b64decode(buffer["uri"][len(prefix):])
        assert len(data) == buffer["byteLength"]
        buffers.append(data)
    for view in doc["bufferViews"]:
        assert 0 <= view["buffer"] < len(buffers)
        assert view["byteOffset"] % 4 == 0 and view["byteOffset"] + view["byteLength"] <= len(buffers[view["buffer"]])
    for accessor in doc["accessors"]:
        view = doc["bufferViews"][accessor["bufferView"]]
        assert accessor["count"] * COMPONENTS[accessor["type"]] * BYTES[accessor["componentType"]] <= view["byteLength"]
    for mesh in doc["meshes"]:
        for primitive in mesh["primitives"]:
            assert all(0 <= a < len(doc["accessors"]) for a in primitive["attributes"].values())
            assert 0 <= primitive["material"] < len(doc["materials"])
    (material,) = doc["materials"]
    pbr = material["pbrMetallicRoughness"]
    for info in (pbr["baseColorTexture"], pbr["metallicRoughnessTexture"], material["normalTexture"]):
        texture = doc["textures"][info["index"]]
        assert 0 <= texture["sampler"] < len(doc["samplers"]) and 0 <= texture["source"] < len(doc["images"])
    for image in doc["images"]:
        assert (path.parent / image["uri"]).is_file() and image["mimeType"] == "image/png"
    return doc


def accessor_array(doc: dict, index: int) -> np.ndarray:
    accessor = doc["accessors"][index]
    view = doc["bufferViews"][accessor["bufferView"]]
    data = base64.b64decode(doc["buffers"][view["buffer"]]["uri"].split(",", 1)[1])
    dtype = {5126: np.float32, 5123: np.uint16}[accessor["componentType"]]
    flat = np.frombuffer(data[view["byteOffset"] : view["byteOffset"] + view["byteLength"]], dtype=dtype)
    return flat[: accessor["count"] * COMPONENTS[accessor["type"]]].reshape(accessor["count"], -1)


def texture_of(doc: dict, path: Path, info: dict) -> np.ndarray:
    image = doc["images"][doc["textures"][info["index"]]["source"]]
    return read_image(path.parent / image["uri"])


def test_gltf_is_valid_and_textures_hold_the_metal_rough_maps(tmp_path, mixed):
    path = export_gltf(mixed, tmp_path / "out" / "material.gltf")
    assert path == tmp_path / "out" / "material.gltf"
    doc = check_gltf_structure(path)
    material = doc["materials"][0]
    base = texture_of(doc, path, material["pbrMetallicRoughness"]["baseColorTexture"])
    packed = texture_of(doc, path, material["pbrMetallicRoughness"]["metallicRoughnessTexture"])
    normal = texture_of(doc, path, material["normalTexture"])
    assert base.shape == packed.shape == normal.shape == (H, W, 3)
    # Both halves come back with the base colour they were made from (sRGB-encoded) and their metallic.
    expected_base = linear_to_srgb(torch.tensor([0.8, 0.5, 0.2])).numpy()
    np.testing.assert_allclose(base.reshape(-1, 3), np.tile(expected_base, (H * W, 1)), atol=0.6 / 255)
    np.testing.assert_allclose(packed[:, : W // 2, 2], 0.0, atol=0.6 / 255)
    np.testing.assert_allclose(packed[:, W // 2 :, 2], 1.0, atol=0.6 / 255)
    np.testing.assert_allclose(packed[:, :, 1], mixed[6].numpy(), atol=0.6 / 255)  # roughness in G, as is
    np.testing.assert_allclose(packed[:, :, 0], 1.0)
    np.testing.assert_allclose(normal * 2 - 1, np.broadcast_to(mixed[7:, 0, 0].numpy(), (H, W, 3)), atol=1.2 / 255)


def test_coloured_dielectric_specular_follows_the_maps_conversion(tmp_path):
    svbrdf = uniform_svbrdf(diffuse=(0.3, 0.3, 0.3), specular=(0.1, 0.1, 0.1), roughness=0.5)
    path = export_gltf(svbrdf, tmp_path / "grey.gltf")
    doc = check_gltf_structure(path)
    packed = texture_of(doc, path, doc["materials"][0]["pbrMetallicRoughness"]["metallicRoughnessTexture"])
    base = texture_of(doc, path, doc["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"])
    # base = d + s - 0.04 = 0.36; m = 3·0.06 / (3·0.36) = 1/6
    np.testing.assert_allclose(packed[..., 2], 1 / 6, atol=0.6 / 255)
    np.testing.assert_allclose(base, linear_to_srgb(torch.tensor(0.36)).item(), atol=0.6 / 255)


def test_gltf_quad_faces_the_viewer_with_the_image_top_up(tmp_path, mixed):
    doc = check_gltf_structure(export_gltf(mixed, tmp_path / "m.gltf"))
    attributes = doc["meshes"][0]["primitives"][0]["attributes"]
    positions, normals = accessor_array(doc, attributes["POSITION"]), accessor_array(doc, attributes["NORMAL"])
    tangents, uvs = accessor_array(doc, attributes["TANGENT"]), accessor_array(doc, attributes["TEXCOORD_0"])
    indices = accessor_array(doc, doc["meshes"][0]["primitives"][0]["indices"]).reshape(-1, 3)
    position_accessor = doc["accessors"][attributes["POSITION"]]
    np.testing.assert_allclose(position_accessor["min"], positions.min(axis=0))
    np.testing.assert_allclose(position_accessor["max"], positions.max(axis=0))
    assert indices.max() < len(positions)
    # The quad has the maps' aspect ratio (W:H = 3:2), 2 units on the longer side.
    np.testing.assert_allclose(positions.max(axis=0) - positions.min(axis=0), [2.0, 2.0 * H / W, 0.0])
    # Counter-clockwise (front) faces whose geometric normal is the +z vertex normal.
    for a, b, c in indices:
        face = np.cross(positions[b] - positions[a], positions[c] - positions[a])
        assert face[2] > 0 and np.allclose(face[:2], 0)
    np.testing.assert_allclose(normals, np.tile([0, 0, 1], (4, 1)))
    # UV (0, 0) is the image's top-left texel: it sits at the top-left corner, and u grows with x.
    top_left = positions[np.flatnonzero((uvs == [0, 0]).all(axis=1))[0]]
    assert top_left[0] < 0 and top_left[1] > 0
    for p, uv in zip(positions, uvs):
        assert (uv[0] > 0.5) == (p[0] > 0) and (uv[1] > 0.5) == (p[1] < 0)
    # Tangent +x and bitangent cross(n, t)·w = +y: the normal map's green channel points up the image.
    bitangents = np.cross(normals, tangents[:, :3]) * tangents[:, 3:]
    np.testing.assert_allclose(tangents[:, :3], np.tile([1, 0, 0], (4, 1)))
    np.testing.assert_allclose(bitangents, np.tile([0, 1, 0], (4, 1)))


def check_materialx(path: Path) -> ET.Element:
    root = ET.parse(path).getroot()
    assert root.tag == "materialx" and root.get("version") == "1.38"
    (material,) = root.findall("surfacematerial")
    (shader_input,) = material.findall("input")
    (shader,) = [e for e in root if e.get("name") == shader_input.get("nodename")]
    assert shader.tag == "standard_surface" and shader.get("type") == "surfaceshader"
    graphs = {g.get("name"): g for g in root.findall("nodegraph")}
    for connection in shader.findall("input"):
        if connection.get("nodegraph") is None:
            continue
        graph = graphs[connection.get("nodegraph")]
        (output,) = [o for o in graph.findall("output") if o.get("name") == connection.get("output")]
        assert output.get("type") == connection.get("type")
        assert any(node.get("name") == output.get("nodename") for node in graph)
    for file_input in root.iter("input"):
        if file_input.get("type") == "filename":
            assert (path.parent / file_input.get("value")).is_file()
    return root


def test_materialx_parses_and_validates_against_the_standard_libraries(tmp_path, mixed):
    path = export_materialx(mixed, tmp_path / "material.mtlx")
    root = check_materialx(path)
    connected = {i.get("name") for i in root.find("standard_surface").findall("input")}
    assert {"base_color", "metalness", "specular_roughness", "normal"} <= connected
    base_file = next(i for i in root.iter("input") if i.get("type") == "filename" and "baseColor" in i.get("value"))
    assert base_file.get("colorspace") == "srgb_texture"

    document = mx.createDocument()
    mx.readFromXmlFile(document, str(path))
    libraries = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), libraries)
    document.importLibrary(libraries)
    valid, message = document.validate()
    assert valid, message
    (material,) = document.getMaterialNodes()
    (shader,) = mx.getShaderNodes(material)
    assert shader.getCategory() == "standard_surface"


def test_export_material_writes_both_sharing_textures(tmp_path, mixed):
    paths = export_material(mixed, tmp_path / "both", name="brick-01")
    check_gltf_structure(paths["gltf"])
    check_materialx(paths["mtlx"])
    assert sorted(p.name for p in (tmp_path / "both").iterdir()) == [
        "brick-01.gltf", "brick-01.mtlx", "brick-01_baseColor.png", "brick-01_metallicRoughness.png", "brick-01_normal.png",
    ]


def test_rewriting_is_atomic_and_a_failed_write_keeps_the_old_files(tmp_path, mixed, monkeypatch):
    path = export_gltf(mixed, tmp_path / "m.gltf")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    darker = mixed.clone()
    darker[0:3] = 0.1

    def refuse(source, target):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", refuse)  # every atomic write's last step fails
    with pytest.raises(MaterialError, match=r"m_baseColor.png: writing failed \(disk full\)"):
        export_gltf(darker, path)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # old files intact, no temp files
    monkeypatch.undo()
    export_gltf(darker, path)
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert sorted(after) == sorted(before) and after["m_baseColor.png"] != before["m_baseColor.png"]
    check_gltf_structure(path)


@pytest.mark.parametrize(
    ("svbrdf", "target", "message"),
    [
        (torch.rand(10, 8, 8), "m.obj", "ending in .gltf"),
        (torch.rand(2, 10, 8, 8), "m.gltf", r"shape \(10, H, W\)"),
        (torch.rand(9, 8, 8), "m.gltf", r"\(\.\.\., 10, H, W\)"),
        (torch.full((10, 8, 8), float("nan")), "m.gltf", "NaN"),
        (torch.rand(10, 8, 8), "my material.gltf", "letters, digits"),
    ],
)
def test_bad_input_is_refused_and_nothing_is_written(tmp_path, svbrdf, target, message):
    with pytest.raises(ValueError, match=message):
        export_gltf(svbrdf, tmp_path / target)
    assert [p for p in tmp_path.iterdir() if p.is_file()] == []
    assert not any(name.startswith(".") for name in os.listdir(tmp_path))
