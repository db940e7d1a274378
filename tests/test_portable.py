"""torchrig.portable: hashes, the source check, which .gltf resources travel, staging and the portable config.

(A .gltf with external buffers staged and reloaded, and source info by name and hash: tests/test_cli.py.)
"""

import hashlib
import json
import os

import pytest
import yaml

from torchrig.config import load_config
from torchrig.errors import TorchrigError
from torchrig.gltf.reader import GltfError, GltfFile
from torchrig.portable import (
    SourceMismatchError,
    _gltf_resources,
    _stage,
    check_sha256,
    file_sha256,
    portable_config,
    portable_source_info,
)


def test_file_sha256_over_several_chunks(tmp_path):
    data = os.urandom(1024) * 2500  # 2.5 MB: more than one 1 MiB chunk
    (tmp_path / "a.bin").write_bytes(data)
    assert file_sha256(tmp_path / "a.bin") == hashlib.sha256(data).hexdigest()
    (tmp_path / "empty").write_bytes(b"")
    assert file_sha256(str(tmp_path / "empty")) == hashlib.sha256(b"").hexdigest()


def test_source_info_never_keeps_a_path(tmp_path):
    info = portable_source_info({"path": str(tmp_path / "gone" / "x.glb"), "kind": "gltf"})
    assert info == {"kind": "gltf", "file": "x.glb"}  # a missing file: its name, no hash
    original = {"path": str(tmp_path / "y.glb"), "kind": "gltf"}
    (tmp_path / "y.glb").write_bytes(b"glTF")
    out = portable_source_info(original)
    assert "path" not in out and out["sha256"] == hashlib.sha256(b"glTF").hexdigest()
    assert "path" in original  # the argument is not modified
    assert portable_source_info({"path": "", "kind": "demo"}) == {"kind": "demo"}


def test_check_sha256(tmp_path):
    f = tmp_path / "s.glb"
    f.write_bytes(b"abc")
    digest = hashlib.sha256(b"abc").hexdigest()
    check_sha256(f, digest)
    check_sha256(f, digest.upper())  # case does not matter
    check_sha256(f, None)
    check_sha256(tmp_path / "missing.glb", digest)  # nothing to check: the loader reports the missing file
    with pytest.raises(
        SourceMismatchError, match=rf"evaluate.poses: .*s.glb has SHA-256 {digest}, but the run recorded 00"
    ):
        check_sha256(f, "00", key="evaluate.poses")
    assert issubclass(SourceMismatchError, TorchrigError) and issubclass(SourceMismatchError, ValueError)


def test_only_relative_resources_inside_the_folder_travel(tmp_path):
    doc = {"buffers": [{"uri": "data:application/octet-stream;base64,AA=="}, {"uri": "bin/a.bin"},
                       {"byteLength": 3}, 7],
           "images": [{"uri": "tex/c.png"}, {"uri": ""}, {"bufferView": 0}]}  # fmt: skip
    (tmp_path / "a.gltf").write_text(json.dumps(doc))
    assert [name for name, _, _ in _gltf_resources(tmp_path / "a.gltf")] == ["bin/a.bin", "tex/c.png"]
    for outside in (
        "../up.bin",
        "/abs.bin",
        "http://x/y.bin",
    ):  # a URI out of the asset's folder is refused, never copied
        (tmp_path / "o.gltf").write_text(json.dumps({"buffers": [{"uri": outside}]}))
        with pytest.raises(GltfError, match="refused"):
            _gltf_resources(tmp_path / "o.gltf")
    (tmp_path / "b.gltf").write_text("{broken")
    with pytest.raises(GltfError, match="b.gltf"):
        _gltf_resources(tmp_path / "b.gltf")
    (tmp_path / "c.glb").write_text(json.dumps(doc))
    assert _gltf_resources(tmp_path / "c.glb") == []  # a .glb carries its own buffers


def test_stage_copies_the_file_and_its_resources_once(tmp_path):
    src = tmp_path / "asset"
    (src / "bin").mkdir(parents=True)
    (src / "bin" / "a.bin").write_bytes(b"\x01\x02")
    (src / "m.gltf").write_text(json.dumps({"buffers": [{"uri": "bin/a.bin"}, {"uri": "bin/missing.bin"}]}))
    dest = _stage(src / "m.gltf", tmp_path / "run" / "source")
    assert dest == tmp_path / "run" / "source" / "m.gltf" and dest.read_bytes() == (src / "m.gltf").read_bytes()
    assert (tmp_path / "run" / "source" / "bin" / "a.bin").read_bytes() == b"\x01\x02"
    os.utime(dest, (1, 1))
    _stage(src / "m.gltf", tmp_path / "run" / "source")  # the same bytes: not copied again
    assert dest.stat().st_mtime == 1


def test_portable_config_stages_the_source_and_the_extra_poses(tmp_path):
    (tmp_path / "rig.glb").write_bytes(b"glTF-bytes")
    (tmp_path / "extra.npz").write_bytes(b"npz-bytes")
    cfg = load_config(None, ["source.kind=gltf", f"source.path={tmp_path / 'rig.glb'}",
                             f"evaluate.poses={tmp_path / 'extra.npz'}", f"run.dir={tmp_path / 'runs'}"])  # fmt: skip
    run = tmp_path / "runs" / "r"
    text = portable_config(cfg, run)
    doc = yaml.safe_load(text)
    assert doc["source"]["path"] == "source/rig.glb" and doc["evaluate"]["poses"] == "source/extra.npz"
    assert doc["source"]["sha256"] == hashlib.sha256(b"glTF-bytes").hexdigest()
    assert doc["run"].get("dir") is None and str(tmp_path) not in text  # no path of this machine
    assert (run / "source" / "rig.glb").read_bytes() == b"glTF-bytes"
    assert cfg.source.path == str(tmp_path / "rig.glb")  # the config in memory is unchanged


def test_percent_encoded_resource_uris_are_staged(tmp_path):
    (tmp_path / "asset" / "my bin").mkdir(parents=True)
    (tmp_path / "asset" / "my bin" / "a.bin").write_bytes(b"xy")
    doc = {"asset": {"version": "2.0"}, "buffers": [{"uri": "my%20bin/a.bin", "byteLength": 2}]}
    (tmp_path / "asset" / "m.gltf").write_text(json.dumps(doc))
    assert GltfFile(tmp_path / "asset" / "m.gltf").buffer(0) == b"xy"  # the original loads
    staged = _stage(tmp_path / "asset" / "m.gltf", tmp_path / "run" / "source")
    assert GltfFile(staged).buffer(0) == b"xy"  # so must the copy
