"""A run folder, a ``.partial`` or an asset folder handed over by someone else (docs/security.md): no symbolic
link is followed out of it, ``torchrig view`` serves the run's regular files only, resources are bounded, and
every malformed input gives one line naming the file, exit status 2 and no half-written run."""

from __future__ import annotations

import base64
import contextlib
import copy
import http.client
import io
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrig.cli import main
from torchrig.config import load_config
from torchrig.errors import RunError
from torchrig.io.npz import NpzError, load_baked
from torchrig.report.plots import MAX_STEM, file_stems
from torchrig.rundir import MARKER, Checkpoints, load_checkpoint, open_run

ROOT = Path(__file__).resolve().parent.parent
SIMPLE = ROOT / "tests" / "assets" / "SimpleSkin.gltf"  # 10 vertices, 2 joints, one clip, data URIs
TINY = ["sampling.budget=30", "sampling.per_joint=6", "sampling.test_poses=8", "fit.max_helpers=1",
        "fit.max_rounds=3", "fit.max_rounds_per_helper=2", "refine.iterations=5", "run.progress=false",
        "evaluate.image=false", "evaluate.baseline=false"]  # fmt: skip
LONG = "\x1b[31m" + "a" * 300  # a 300-character clip name with a terminal escape sequence


def _cli(*argv: str) -> tuple[int, str, str]:
    """``torchrig ARGV`` in this process: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


def _one_line_error(err: str, *needles: str) -> None:
    """``err`` is exactly one ``error: ...`` line holding each needle, no traceback, no raw control character."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err and "\x1b" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def _asset(folder: Path, doc: dict | None = None) -> Path:
    """SimpleSkin in ``folder`` with its buffers in files whose URIs are percent-encoded (``my%20buf0.bin``), and
    three clips: one with a 300-character name holding an escape sequence, two whose names sanitise alike."""
    doc = copy.deepcopy(doc or json.loads(SIMPLE.read_text()))
    folder.mkdir(parents=True, exist_ok=True)
    for i, b in enumerate(doc["buffers"]):
        if b["uri"].startswith("data:"):
            (folder / f"my buf{i}.bin").write_bytes(base64.b64decode(b["uri"].split(",", 1)[1]))
            b["uri"] = f"my%20buf{i}.bin"
    anim = doc["animations"][0]
    doc["animations"] = [{**copy.deepcopy(anim), "name": n} for n in (LONG, "walk/1", "walk?1")]
    path = folder / "skin.gltf"
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A finished run of :func:`_asset` (converted through the command line)."""
    tmp = tmp_path_factory.mktemp("untrusted")
    code, out, err = _cli("convert", str(_asset(tmp / "asset")), *TINY, f"run.dir={tmp / 'run'}")
    assert code == 0, err
    assert "\x1b" not in out and "\\x1b[31m" in out  # the clip's name printed with its escape sequence escaped
    return tmp / "run"


def _copy(run: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "theirs"
    shutil.copytree(run, dst, symlinks=True)
    return dst


# --- a finished run: names from the asset ------------------------------------------------------------------
def test_the_percent_encoded_buffers_are_copied_and_the_run_re_evaluates(run, tmp_path):
    assert sorted(p.name for p in (run / "source").iterdir()) == ["my buf0.bin", "my buf1.bin", "my buf2.bin",
                                                                  "my buf3.bin", "skin.gltf"]  # fmt: skip
    moved = _copy(run, tmp_path)  # the original asset folder is not needed
    code, out, err = _cli("evaluate", str(moved))
    assert code == 0, err
    assert "\x1b" not in out


def test_report_file_names_are_short_and_distinct(run):
    pngs = sorted(p.name for p in (run / "report").glob("clip_*.png"))
    assert len(pngs) == 3 and all(len(p) <= len("clip_.png") + MAX_STEM for p in pngs)
    stems = file_stems(["clip:walk/1", "clip:walk?1", "clip:Walk_1", "clip:" + "b" * 300, "clip:" + "b" * 301])
    assert stems["clip:walk/1"] == "walk_1" and len(set(s.casefold() for s in stems.values())) == 5
    assert all(len(s) <= MAX_STEM for s in stems.values())


# --- symbolic links inside a run folder ----------------------------------------------------------------------
def test_evaluate_follows_no_link_out_of_the_run(run, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "clip_mine.png").write_bytes(b"my picture")
    private = tmp_path / "private.txt"
    private.write_text("SECRET")
    cases = {
        "report": lambda r: (shutil.rmtree(r / "report"), (r / "report").symlink_to(elsewhere)),
        "report/index.html": lambda r: ((r / "report" / "index.html").unlink(),
                                        (r / "report" / "index.html").symlink_to(private)),
        "worst_pose.png": lambda r: (r / "worst_pose.png").symlink_to(private),
        "checkpoints": lambda r: (shutil.move(r / "checkpoints", tmp_path / "ck"),
                                  (r / "checkpoints").symlink_to(tmp_path / "ck")),
    }  # fmt: skip
    for link, make in cases.items():
        theirs = _copy(run, tmp_path)
        make(theirs)
        index = (theirs / "report" / "index.html").read_bytes() if link != "report" else None
        code, _, err = _cli("evaluate", str(theirs))
        assert code == 2, (link, err)
        _one_line_error(err, str(theirs / link), "symbolic link")
        assert sorted(p.name for p in elsewhere.iterdir()) == ["clip_mine.png"]
        assert private.read_text() == "SECRET"
        if index is not None and link != "report/index.html":
            assert (theirs / "report" / "index.html").read_bytes() == index  # nothing rewritten
        shutil.rmtree(theirs)
        shutil.rmtree(tmp_path / "ck", ignore_errors=True)


def _serve(run_dir: Path) -> tuple[subprocess.Popen, int]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen([sys.executable, "-m", "torchrig.cli", "view", str(run_dir), "--port", "0"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)  # fmt: skip
    line = p.stdout.readline()
    assert line.startswith("viewer: http://127.0.0.1:"), (line, p.stderr.read() if p.poll() is not None else "")
    return p, int(line.split(":")[3].split("/")[0])


def _get(port: int, path: str, host: str | None = None) -> tuple[int, bytes]:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    c.putrequest("GET", path, skip_host=True)
    c.putheader("Host", f"127.0.0.1:{port}" if host is None else host)
    c.endheaders()
    r = c.getresponse()
    body = r.read()
    c.close()
    return r.status, body


def test_view_serves_regular_files_of_the_run_only(run, tmp_path):
    theirs = _copy(run, tmp_path)
    (theirs / "report" / "viewer.html").write_text("<script>their code</script>")
    (theirs / "report" / "root").symlink_to("/")
    code, _, err = _cli("view", str(theirs), "--port", "0")
    assert code == 2
    _one_line_error(err, str(theirs / "report" / "root"), "symbolic link")
    (theirs / "report" / "root").unlink()
    p, port = _serve(theirs)
    try:
        (theirs / "report" / "root").symlink_to("/")  # made while the server runs
        (theirs / "export" / "link.glb").symlink_to(theirs / "export" / "rig.glb")
        status, body = _get(port, "/report/viewer.html")
        package = (ROOT / "torchrig" / "report" / "viewer.html").read_bytes()
        assert status == 200 and body == package  # the package's viewer, never the run's copy
        assert _get(port, "/export/rig.glb")[1][:4] == b"glTF"
        assert _get(port, "/report/viewer/index.json")[0] == 200
        for path in ("/report/root/etc/hostname", "/export/link.glb", "/", "/report/", "/report",
                     "/../../etc/hostname", "/%2e%2e/%2e%2e/etc/hostname", "/nope.txt"):  # fmt: skip
            status, body = _get(port, path)
            assert status == 404 and b"Directory listing" not in body, path
        for host in ("evil.example", f"evil.example:{port}", "127.0.0.1:1", ""):  # DNS rebinding: a foreign Host
            assert _get(port, "/export/rig.glb", host)[0] == 403, host
        assert _get(port, "/export/rig.glb", f"localhost:{port}")[0] == 200
    finally:
        p.terminate()
        p.wait(timeout=30)


def _partial(tmp_path: Path) -> tuple[Path, Path]:
    """A minimal ``.partial`` a resume would continue: the marker, the config, a checkpoint folder."""
    final = tmp_path / "cut"
    run = open_run(load_config(None, ["source.kind=demo", f"run.dir={final}"]))
    run.release()
    return final, run.work


def test_resume_refuses_a_linked_checkpoint_folder(tmp_path):
    final, work = _partial(tmp_path)
    other = tmp_path / "other"
    other.mkdir()
    (other / "state.tmp").write_text("mine")
    (other / "data.txt").write_text("mine")
    (work / "checkpoints").symlink_to(other)
    cfg = load_config(None, ["source.kind=demo", f"run.dir={final}", "resume=true"])
    with pytest.raises(RunError, match="checkpoints: refused: a symbolic link"):
        open_run(cfg)
    assert sorted(p.name for p in other.iterdir()) == ["data.txt", "state.tmp"]


def test_a_partial_that_is_a_link_to_another_run_is_left_alone(tmp_path):
    other = tmp_path / "other_run"
    other.mkdir()
    (other / MARKER).write_text('{"torchrig": "0"}')
    (other / "notes.txt").write_text("my notes")
    (tmp_path / "new.partial").symlink_to(other)
    for extra in ([], ["resume=true"]):
        cfg = load_config(None, ["source.kind=demo", f"run.dir={tmp_path / 'new'}", *extra])
        with pytest.raises(RunError, match="new.partial is a symbolic link"):
            open_run(cfg)
    assert sorted(p.name for p in other.iterdir()) == [MARKER, "notes.txt"]
    (tmp_path / "new").symlink_to(other)
    cfg = load_config(None, ["source.kind=demo", f"run.dir={tmp_path / 'new'}",
                             "run.overwrite=true"])  # fmt: skip
    (tmp_path / "new.partial").unlink()
    with pytest.raises(RunError, match="is a symbolic link; it is not replaced"):
        open_run(cfg)
    assert sorted(p.name for p in other.iterdir()) == [MARKER, "notes.txt"]


def test_the_lock_file_is_never_followed(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    (tmp_path / "cut.partial").mkdir()
    (tmp_path / "cut.partial" / ".lock").symlink_to(victim)
    with pytest.raises(RunError, match="symbolic link"):
        open_run(load_config(None, ["source.kind=demo", f"run.dir={tmp_path / 'cut'}"]))
    assert victim.read_text() == "keep me"


# --- an asset folder: URIs through links -----------------------------------------------------------------------
def test_asset_files_through_a_link_out_of_the_folder_are_not_copied(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "secret.png").write_bytes(b"PRIVATE")
    for key in ("images", "buffers"):
        asset = tmp_path / f"asset_{key}"
        path = _asset(asset)
        (asset / "tex").symlink_to(elsewhere)
        doc = json.loads(path.read_text())
        if key == "images":
            doc["images"] = [{"uri": "tex/secret.png"}]
        else:
            shutil.copyfile(asset / "my buf0.bin", elsewhere / "b.bin")
            doc["buffers"][0]["uri"] = "tex/b.bin"
        path.write_text(json.dumps(doc))
        code, _, err = _cli("convert", str(path), *TINY, f"run.name={key}")
        assert code == 2
        _one_line_error(err, str(path), f"{key[:-1]} 0: URI", "outside the folder")
        assert not (tmp_path / "runs" / key).exists() and not (tmp_path / "runs" / f"{key}.partial").exists()


# --- bounded resources ---------------------------------------------------------------------------------------
_BOMB = "".join(f"{c}: &{c} [{','.join([f'*{p}'] * 9) if p else ','.join(['x'] * 9)}]\n"
                for p, c in zip(["", *"abcdefgh"], "abcdefghi", strict=True))  # fmt: skip


def test_a_yaml_alias_bomb_is_refused(tmp_path, run):
    assert len(_BOMB) < 500 and _BOMB.count("*") == 72  # 9^9 leaves when expanded
    config = tmp_path / "bomb.yaml"
    config.write_text(_BOMB + "fit:\n  max_helpers: *i\n")
    code, _, err = _cli("convert", str(SIMPLE), "--config", str(config), *TINY, f"run.dir={tmp_path / 'r'}")
    assert code == 2
    _one_line_error(err, str(config), "aliases")
    assert len(err) < 500 and not (tmp_path / "r.partial").exists()
    theirs = _copy(run, tmp_path)
    with open(theirs / "config.yaml", "a") as f:
        f.write("\n" + _BOMB)
    code, _, err = _cli("evaluate", str(theirs))
    assert code == 2
    _one_line_error(err, "config.yaml", "aliases")


def _npz_with(tmp_path: Path, name: str, member: str, payload_size: int, header_shape: tuple[int, ...]) -> Path:
    """A zip whose member ``member`` has an ``.npy`` header declaring ``header_shape`` float64 and
    ``payload_size`` zero bytes of data (deflated: a tiny file)."""
    path = tmp_path / name
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": header_shape})
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z, z.open(member, "w", force_zip64=True) as f:
        f.write(header.getvalue())
        block = bytes(1 << 20)
        for i in range(0, payload_size, len(block)):
            f.write(block[: min(len(block), payload_size - i)])
    return path


def test_npz_sizes_are_checked_before_anything_is_inflated(tmp_path, monkeypatch):
    import torchrig.io.npz as npz

    def never(*a, **k):
        raise AssertionError("an array was inflated")

    monkeypatch.setattr(npz, "MIN_INFLATED_CAP", 1 << 20)
    monkeypatch.setattr(np.lib.format, "read_array", never)
    bomb = _npz_with(tmp_path, "bomb.npz", "vertices.npy", 8 << 20, (1 << 20,))  # 8 MiB of zeros in ~8 KiB
    assert bomb.stat().st_size < 100_000
    with pytest.raises(NpzError, match=r"bomb.npz: its arrays would inflate to \d+ bytes, more than the limit"):
        load_baked(bomb)
    liar = _npz_with(tmp_path, "liar.npz", "vertices.npy", 80, (1 << 30,))  # a header claiming 8 GiB
    with pytest.raises(NpzError, match=r"liar.npz: vertices: its header declares shape \(1073741824,\)"):
        load_baked(liar)


def test_data_uris_and_zero_accessors_are_capped(tmp_path):
    doc = json.loads(SIMPLE.read_text())
    big = copy.deepcopy(doc)
    big["buffers"][1]["uri"] += "A" * 4000  # far more base64 than byteLength needs
    (tmp_path / "big.gltf").write_text(json.dumps(big))
    code, _, err = _cli("inspect", str(tmp_path / "big.gltf"))
    assert code == 2
    _one_line_error(err, "big.gltf", "buffer 1: data URI holds", "more than byteLength")
    zero = copy.deepcopy(doc)
    zero["accessors"][1] = {"componentType": 5126, "count": 1 << 23, "type": "VEC3"}  # no bufferView: zeros
    (tmp_path / "zero.gltf").write_text(json.dumps(zero))
    code, _, err = _cli("inspect", str(tmp_path / "zero.gltf"))
    assert code == 2 and "without a bufferView exceeds" in err and "values per byte of the file" in err


# --- malformed inputs: one line, exit 2, nothing left behind -----------------------------------------------------
_GLTF = {
    "list": "[]",
    "null": "null",
    "buffers5": '{"asset": {"version": "2.0"}, "buffers": 5}',
    "deep": "[" * 200_000 + "]" * 200_000,
}


@pytest.mark.parametrize("kind", [*_GLTF, "images5", "position3e38", "zero_scale"])
def test_malformed_gltf_is_one_line_for_convert_and_inspect(kind, tmp_path, monkeypatch):
    import struct

    monkeypatch.chdir(tmp_path)
    path = tmp_path / f"{kind}.gltf"
    doc = json.loads(SIMPLE.read_text())
    if kind in _GLTF:
        path.write_text(_GLTF[kind])
    else:
        if kind == "images5":
            doc["images"] = 5
        elif kind == "zero_scale":
            doc["nodes"][1]["scale"] = [0, 0, 0]
        else:
            acc = doc["accessors"][1]  # POSITION
            view = doc["bufferViews"][acc["bufferView"]]
            raw = bytearray(base64.b64decode(doc["buffers"][view["buffer"]]["uri"].split(",", 1)[1]))
            struct.pack_into("<f", raw, view.get("byteOffset", 0) + 12, 3e38)
            doc["buffers"][view["buffer"]]["uri"] = "data:application/gltf-buffer;base64," + base64.b64encode(
                bytes(raw)
            ).decode("ascii")
        path.write_text(json.dumps(doc))
    for argv in (["convert", str(path), *TINY], ["inspect", str(path)]):
        code, _, err = _cli(*argv)
        assert code == 2, (argv[0], err)
        _one_line_error(err, str(path))
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_inspect_of_a_wrong_or_unreadable_glb_exits_2(tmp_path):
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"gltX" + bytes(20))
    code, _, err = _cli("inspect", str(bad))
    assert code == 2
    _one_line_error(err, str(bad), "not a glTF 2.0 binary")
    doc = json.loads(SIMPLE.read_text())
    doc["skins"][0]["joints"] = [0, 99]  # a node that does not exist: the skinned mesh cannot be read
    broken = tmp_path / "broken.gltf"
    broken.write_text(json.dumps(doc))
    code, out, err = _cli("inspect", str(broken))
    assert code == 2 and "cannot be read" in out
    _one_line_error(err, str(broken), "cannot be read")


def test_broken_run_files_under_evaluate_are_one_line(run, tmp_path):
    sets = load_checkpoint(run / "checkpoints" / "state.pt")["sets"]
    cases = {
        "metrics.json": ("{broken", "invalid JSON"),
        "limits.json": ('{"rom": "clips", "joints": 5}', "not a torchrig limits file"),
        "report/clip_errors.json": ('{"clip:walk/1": {"LBS-only": 3}}', "LBS-only must hold"),
        "checkpoints/state.pt": ({"sets": {**sets, "train_poses": "poses"}}, "sets.train_poses: expected a float"),
    }
    cases["limits.json#list"] = ("[]", "expected a JSON object")
    for name, (content, message) in cases.items():
        theirs = _copy(run, tmp_path)
        file = theirs / name.split("#")[0]
        if isinstance(content, dict):
            torch.save(content, file)
        else:
            file.write_text(content)
        before = {p.name: p.read_bytes() for p in (theirs / "report").iterdir() if p.is_file()}
        code, _, err = _cli("evaluate", str(theirs))
        assert code == 2, (name, err)
        _one_line_error(err, str(file), message)
        after = {p.name: p.read_bytes() for p in (theirs / "report").iterdir() if p.is_file()}
        assert after == before, name  # the report is left as it was
        shutil.rmtree(theirs)


@pytest.mark.parametrize(
    "override, message",
    [("fit.max_helpers=[1", "invalid YAML: expected ',' or ']'"),
     ("run.name=!!python/object/apply:os.system ['touch pwned']", "could not determine a constructor")],
)  # fmt: skip
def test_bad_overrides_are_one_line(override, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, _, err = _cli("convert", str(SIMPLE), *TINY, override)
    assert code == 2
    _one_line_error(err, "override", message)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# --- messages and checkpoints ------------------------------------------------------------------------------------
class _Evil:
    def __reduce__(self):
        return (exec, ("open('pwned', 'w')",))


def test_refusals_never_suggest_the_unsafe_option(tmp_path):
    ckpt = tmp_path / "state.pt"
    torch.save({"sets": _Evil()}, ckpt)
    with pytest.raises(RunError) as e:
        load_checkpoint(ckpt)
    message = str(e.value)
    assert "exec" in message and "\n" not in message
    for unsafe in ("weights_only=False", "will likely succeed", "add_safe_globals", "safe_globals", "trust"):
        assert unsafe not in message
    (tmp_path / "junk.npz").write_bytes(b"\x80\x04not a zip")
    with pytest.raises(NpzError) as e:
        load_baked(tmp_path / "junk.npz")
    assert "unsafe" not in str(e.value) and "allow_pickle" not in str(e.value)
    from rig_factory import minimal

    a = minimal()
    a["joint_names"] = np.arange(len(a["joint_names"]))
    np.savez(tmp_path / "ints.npz", **a)
    with pytest.raises(NpzError, match="joint_names: expected a string array, got dtype int64"):
        load_baked(tmp_path / "ints.npz")


def test_checkpoints_are_fsynced_and_replaced_atomically(tmp_path, monkeypatch):
    ck = Checkpoints(tmp_path / "checkpoints")
    ck.save(sets={"a": torch.ones(2)})
    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(os.readlink(f"/proc/self/fd/{fd}")), real(fd)))
    ck.save(fit={"b": 1})
    assert str(ck.path.with_suffix(".tmp")) in synced and str(ck.path.parent) in synced  # the file, then its folder

    def fail(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", fail)
    with pytest.raises(OSError, match="disk full"):
        ck.save(more=2)
    assert set(load_checkpoint(ck.path)) == {"sets", "fit"}  # the previous checkpoint, whole
