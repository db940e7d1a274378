"""The run directory (torchrig.rundir): nothing but a torchrig run is deleted, no checkpoint executes code,
a resume never mixes configs or loses its state, one process per run directory, no export leftovers."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import pytest
import torch

from torchrig.config import ConfigError, load_config
from torchrig.pipeline import RunError, convert, evaluate_run
from torchrig.rundir import MARKER, is_run_dir, load_checkpoint, open_run, resolve_run_dir

ROOT = Path(__file__).resolve().parent.parent
ASSET = ROOT / "tests" / "assets" / "SimpleSkin.gltf"  # 10 vertices, 2 joints
# run.checkpoint_seconds=0: a checkpoint after every fit round, which these tests kill and resume from
TINY = ["source.kind=gltf", f"source.path={ASSET}", "source.deformer=dqs", "sampling.budget=40",
        "sampling.per_joint=8", "sampling.test_poses=8", "fit.max_helpers=1", "fit.max_rounds=4",
        "fit.max_rounds_per_helper=2", "refine.iterations=10", "evaluate.baseline=false", "evaluate.image=false",
        "run.progress=false", "run.checkpoint_seconds=0"]  # fmt: skip


def _cfg(run_dir: Path, *extra: str):
    return load_config(None, [*TINY, f"run.dir={run_dir}", *extra])


def _train_main(capsys, *args: str) -> tuple[int, str]:
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import train
    finally:
        sys.path.pop(0)
    code = train.main(["--config", str(ROOT / "configs" / "simpleskin_dqs.yaml"), *TINY, *args])
    return code, capsys.readouterr().err


class _Stop(KeyboardInterrupt):
    pass


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory) -> Path:
    """A run interrupted after fit round 1: ``<tmp>/cut.partial`` with sampling and fit checkpointed."""
    tmp = tmp_path_factory.mktemp("interrupted")

    def stop(info):
        if info["round"] >= 1:
            raise _Stop

    with pytest.raises(_Stop):
        convert(_cfg(tmp / "cut"), on_round=stop)
    return tmp / "cut.partial"


def _copy_partial(interrupted: Path, tmp_path: Path) -> tuple[Path, Path]:
    partial = tmp_path / "cut.partial"
    shutil.copytree(interrupted, partial)
    return tmp_path / "cut", partial


class _Evil:
    """Pickles to a call of ``exec``: loading it with ``weights_only=False`` writes ``flag``."""

    def __init__(self, flag: Path) -> None:
        self.flag = flag

    def __reduce__(self):
        return (exec, (f"open({str(self.flag)!r}, 'w').write('pwned')",))


def _write_evil(path: Path, flag: Path) -> None:
    torch.save({"sets": _Evil(flag), "fit_done": True}, path)
    torch.load(path, weights_only=False)  # the crafted file is live: unrestricted unpickling runs its code
    assert flag.read_text() == "pwned"
    flag.unlink()


# --- run.name / run.dir ---------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["", ".", "..", "a/b", "../elsewhere", "x.partial"])
def test_run_name_must_be_a_plain_folder_name(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "earlier").mkdir(parents=True)
    (tmp_path / "runs" / "earlier" / "metrics.json").write_text("{}")
    with pytest.raises((RunError, ConfigError), match=r"run\.name"):  # ConfigError at load, RunError at the run
        convert(load_config(None, [*TINY, f"run.name={name!r}", "run.overwrite=true"]))
    assert (tmp_path / "runs" / "earlier" / "metrics.json").is_file()  # `run.name=''` once wiped every run
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["earlier"]


@pytest.mark.parametrize("value", ["/", ".", "..", "runs/.."])
def test_run_dir_must_name_a_folder(value):
    with pytest.raises(RunError, match=r"run\.dir must name a run folder"):
        resolve_run_dir(load_config(None, [f"run.dir={value}"]))


def test_overwrite_never_deletes_a_folder_that_is_not_a_run(tmp_path):
    mine = tmp_path / "my_files"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    with pytest.raises(RunError, match=rf"{MARKER}.*not deleted") as e:
        convert(_cfg(mine, "run.overwrite=true"))
    assert str(mine) in str(e.value)
    assert (mine / "thesis.tex").read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["my_files"]  # no .partial left behind


def test_a_partial_folder_that_is_not_ours_is_left_alone(tmp_path):
    (tmp_path / "cut.partial").mkdir()
    (tmp_path / "cut.partial" / "notes.txt").write_text("mine")
    for extra in ([], ["resume=true"]):
        with pytest.raises(RunError, match="not a torchrig run directory"):
            convert(_cfg(tmp_path / "cut", *extra))
    assert (tmp_path / "cut.partial" / "notes.txt").read_text() == "mine"


def test_overwrite_replaces_a_run_and_nothing_beside_it(tmp_path):
    final = tmp_path / "run"
    first = open_run(_cfg(final))
    (first.work / "old.txt").write_text("first run")
    assert first.finish() == final and is_run_dir(final) and (final / "old.txt").is_file()
    assert not (final / ".lock").exists() and not (tmp_path / "run.partial").exists()
    (tmp_path / "run.old").mkdir()  # an unrelated folder the old swap used as its trash (and deleted)
    (tmp_path / "run.old" / "keep.txt").write_text("keep")
    with pytest.raises(RunError, match="exists"):
        open_run(_cfg(final))
    second = open_run(_cfg(final, "run.overwrite=true"))
    (second.work / "new.txt").write_text("second run")
    second.finish()
    assert sorted(p.name for p in final.iterdir()) == [MARKER, "config.yaml", "new.txt", "source"]  # source: its copy
    assert (tmp_path / "run.old" / "keep.txt").read_text() == "keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "run.old"]
    marker = json.loads((final / MARKER).read_text())
    assert marker["torchrig"] and len(marker["config_sha256"]) == 64 and len(marker["source_sha256"]) == 64


def test_unusable_run_dir_is_a_clear_error(tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [
        (a_file, "exists and is not a directory"),
        (a_file / "run", f"cannot create the folder {a_file}"),
        (Path("/proc/torchrig-test/run"), "cannot create"),  # unwritable, even for root
    ]
    if os.geteuid() != 0:
        ro = tmp_path / "read_only"
        ro.mkdir(mode=0o500)
        cases.append((ro / "run", "not writable"))
    for path, message in cases:
        code, err = _train_main(capsys, f"run.dir={path}")
        assert code == 2 and message in err, (path, err)
        assert "Traceback" not in err
    assert a_file.read_text() == "x"


# --- checkpoints: plain data only -----------------------------------------------------------------------
def test_real_checkpoints_load_with_weights_only(interrupted):
    state = load_checkpoint(interrupted / "checkpoints" / "state.pt")
    assert {"sets", "fit", "timing"} <= set(state)
    assert state["sets"]["train_poses"].shape == (40, 2, 4) and state["fit"]["history"]


def test_a_crafted_checkpoint_is_refused_and_never_executed(interrupted, tmp_path):
    final, partial = _copy_partial(interrupted, tmp_path)
    flag = tmp_path / "pwned"
    _write_evil(partial / "checkpoints" / "state.pt", flag)
    with pytest.raises(RunError, match="refused to load.*weights_only=True"):
        convert(_cfg(final, "resume=true"))
    assert not flag.exists()
    assert (partial / "checkpoints" / "state.pt").is_file()  # a failing resume keeps its state


def test_evaluate_refuses_a_crafted_checkpoint(tmp_path, capsys):
    run = tmp_path / "someone_elses_run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "export").mkdir()
    (run / "export" / "rig.glb").write_bytes(b"")
    (run / "export" / "controller.onnx").write_bytes(b"")
    (run / "config.yaml").write_text(f"source:\n  kind: gltf\n  path: {ASSET}\n")
    (run / "metrics.json").write_text("{}")  # scripts/evaluate.py is `torchrig evaluate`: it rebuilds the report
    flag = tmp_path / "pwned"
    _write_evil(run / "checkpoints" / "state.pt", flag)
    with pytest.raises(RunError, match="refused to load"):
        evaluate_run(run)
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import evaluate
    finally:
        sys.path.pop(0)
    assert evaluate.main([str(run)]) == 2
    err = capsys.readouterr().err
    assert "refused to load" in err and "Traceback" not in err
    assert not flag.exists()


def test_a_corrupt_checkpoint_fails_resume_and_keeps_the_partial(interrupted, tmp_path):
    final, partial = _copy_partial(interrupted, tmp_path)
    ckpt = partial / "checkpoints" / "state.pt"
    ckpt.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    with pytest.raises(RunError, match=f"{ckpt}: refused to load"):
        convert(_cfg(final, "resume=true"))
    assert ckpt.is_file() and is_run_dir(partial)


# --- resume: the same config, the same source ---------------------------------------------------------
def test_resume_with_a_different_config_is_refused(interrupted, tmp_path):
    final, partial = _copy_partial(interrupted, tmp_path)
    before = (partial / "checkpoints" / "state.pt").read_bytes()
    with pytest.raises(RunError, match=r"differs .* in fit\.max_helpers, refine\.lr, sampling\.budget \(see"):
        convert(_cfg(final, "resume=true", "fit.max_helpers=2", "sampling.budget=50", "refine.lr=0.5"))
    with pytest.raises(RunError, match=r"differs .* in source\.deformer"):
        convert(_cfg(final, "resume=true", "source.deformer=lbs"))
    assert (partial / "checkpoints" / "state.pt").read_bytes() == before  # refused: nothing touched
    # where and how the run is written is not part of the result: these resume
    run = open_run(_cfg(final, "resume=true", "run.progress=true", "run.checkpoint_every=2"))
    run.release()


def test_resume_refuses_a_changed_source_file(tmp_path):
    asset = tmp_path / "asset.gltf"
    shutil.copy(ASSET, asset)
    cfg = load_config(None, [*TINY, f"source.path={asset}", f"run.dir={tmp_path / 'run'}"])
    open_run(cfg).release()  # created, then "killed"
    asset.write_text(asset.read_text() + " ")
    cfg.resume = True
    with pytest.raises(RunError, match=f"source file {asset} changed"):
        open_run(cfg)
    assert is_run_dir(tmp_path / "run.partial")


def test_resume_removes_a_killed_exports_leftovers(interrupted, tmp_path):
    final, partial = _copy_partial(interrupted, tmp_path)
    (partial / ".export.tmp-x1y2").mkdir()
    (partial / ".export.tmp-x1y2" / "controller.onnx").write_bytes(b"half")
    (partial / "checkpoints" / "state.tmp").write_bytes(b"half a checkpoint")
    done = convert(_cfg(final, "resume=true"))
    assert sorted(p.name for p in done.iterdir() if p.name.startswith(".")) == [MARKER]
    assert sorted(p.name for p in (done / "checkpoints").iterdir()) == ["state.pt"]
    assert (done / "export" / "controller.onnx").stat().st_size > 100


# --- one process per run directory ------------------------------------------------------------------------
def test_a_second_process_on_the_same_run_is_refused(tmp_path):
    holder = open_run(_cfg(tmp_path / "run"))
    (holder.work / "work.txt").write_text("in progress")
    try:
        for extra in (["resume=true"], [], ["run.overwrite=true"]):
            with pytest.raises(RunError, match=rf"in use by another torchrig process \(pid {os.getpid()}"):
                open_run(_cfg(tmp_path / "run", *extra))
        assert (holder.work / "work.txt").read_text() == "in progress"
    finally:
        holder.release()
    again = open_run(_cfg(tmp_path / "run", "resume=true"))  # the lock is free once released
    again.release()
    assert (tmp_path / "run.partial" / "work.txt").is_file()
