"""torchrig.convert_args: the config of one conversion from ``ASSET``, ``--config FILE`` and ``key=value``.

tests/test_cli.py checks the precedence on the shared assets; here: each suffix's kind, names and paths YAML would
read as something else, the working directory, and the errors for a bad ASSET.
"""

from __future__ import annotations

import pytest
import yaml

from torchrig.configtools import ConfigError
from torchrig.convert_args import _explicit_keys, convert_config


@pytest.mark.parametrize(
    ("name", "kind"),
    [("a.glb", "gltf"), ("a.gltf", "gltf"), ("a.npz", "npz"), ("a.blend", "blender"), ("a.fbx", "blender"),
     ("A.GLB", "gltf"), ("b.Blend", "blender")],
)  # fmt: skip
def test_the_kind_comes_from_the_suffix_in_any_case(tmp_path, name, kind):
    (tmp_path / name).write_bytes(b"")
    cfg = convert_config(str(tmp_path / name), None, [])
    assert (cfg.source.kind, cfg.source.path, cfg.run.name) == (kind, str(tmp_path / name), name.split(".")[0])


def test_an_override_chooses_another_kind(tmp_path):
    (tmp_path / "a.glb").write_bytes(b"")
    assert convert_config(str(tmp_path / "a.glb"), None, ["source.kind=blender"]).source.kind == "blender"


@pytest.mark.parametrize("stem", ["true", "null", "1e3", "007", "a: b", "#x", "[1]", 'it\'s "q"', "ünï"])
def test_a_stem_yaml_would_misread_is_the_run_name_as_written(tmp_path, stem):
    folder = tmp_path / "dir: #1"  # and so is the path
    folder.mkdir()
    asset = folder / f"{stem}.npz"
    asset.write_bytes(b"")
    cfg = convert_config(str(asset), None, [])
    assert cfg.run.name == stem and isinstance(cfg.run.name, str)
    assert cfg.source.path == str(asset)


def test_a_relative_asset_is_resolved_against_the_working_directory(tmp_path, monkeypatch):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "rig.glb").write_bytes(b"")
    monkeypatch.chdir(tmp_path)
    assert convert_config("sub/rig.glb", None, []).source.path == str((tmp_path / "sub" / "rig.glb").resolve())


def test_the_run_name_override_is_recognised_with_spaces_around_the_key(tmp_path):
    (tmp_path / "a.glb").write_bytes(b"")
    assert convert_config(str(tmp_path / "a.glb"), None, [" run.name =b"]).run.name == "b"


def test_a_config_file_that_does_not_name_its_run_gets_the_asset_stem(tmp_path):
    (tmp_path / "rig.npz").write_bytes(b"")
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump({"run": {"dtype": "float64"}, "fit": {"max_helpers": 3}}))
    cfg = convert_config(str(tmp_path / "rig.npz"), str(f), [])
    assert (cfg.run.name, cfg.fit.max_helpers, cfg.source.kind) == ("rig", 3, "npz")


def test_a_config_file_alone(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump({"run": {"name": "mine"}, "source": {"kind": "demo"}}))
    cfg = convert_config(None, str(f), ["fit.max_helpers=1"])
    assert (cfg.run.name, cfg.source.kind, cfg.fit.max_helpers) == ("mine", "demo", 1)


@pytest.mark.parametrize("name", ["rig.obj", "rig", "rig.glb.bak", "rig.tar.gz"])
def test_an_asset_of_another_kind_is_refused_naming_its_suffix(tmp_path, name):
    (tmp_path / name).write_bytes(b"")
    with pytest.raises(ConfigError, match=r"expected a \.glb, \.gltf, \.npz, \.blend or \.fbx file, got suffix"):
        convert_config(str(tmp_path / name), None, [])


def test_a_missing_asset_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="file not found") as e:
        convert_config(str(tmp_path / "nope.glb"), None, [])
    assert "nope.glb" in str(e.value)
    (tmp_path / "folder.glb").mkdir()  # a folder is not a file
    with pytest.raises(ConfigError, match="file not found"):
        convert_config(str(tmp_path / "folder.glb"), None, [])


def test_neither_asset_nor_config_is_refused():
    with pytest.raises(ConfigError, match=r"give an ASSET .* or --config FILE"):
        convert_config(None, None, ["run.name=x"])


def test_explicit_keys_are_every_dotted_prefix(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump({"run": {"name": "x", "sub": {"deep": 1}}, "fit": {}}))
    assert _explicit_keys(str(f)) == {"run", "run.name", "run.sub", "run.sub.deep", "fit"}
