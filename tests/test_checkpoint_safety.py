"""No byte of a refused file is ever unpickled: payload files of every format leave no trace.

Each payload, when unpickled by anything, creates a marker file. The tests hand the
payloads to every command that reads a checkpoint (`drat eval`, `drat train --resume`,
`drat sweep`'s resume of a run, `drat plot`) and assert that the marker never appears
and that each command answers with one clear paragraph.
"""

from __future__ import annotations

import io
import os
import pickle
import random
import shutil
import zipfile
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from drat_cli import checkpoint, rundir
from drat_cli.checkpoint_inspect import LEGACY_MAGIC, inspect_refused, read_tree
from drat_cli.cli import main

SMOKE = ("--env", "point-robot", "--method", "air", "--preset", "smoke", "--quiet")


class Payload:
    """Unpickling this creates `marker` (builtins.open in write mode): a stand-in for code."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


class ShellPayload(Payload):
    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def one_line(out: str) -> str:
    assert "Traceback" not in out, out
    text = " ".join(out.split())
    assert text.startswith("error:"), out
    return text


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("safety") / "run"
    result = CliRunner().invoke(main, ["train", *SMOKE, "--run-dir", str(run)])
    assert result.exit_code == 0, result.output
    return run


def real_state(trained: Path) -> dict:
    return torch.load(trained / "checkpoints" / "latest.pt", weights_only=True)


def payload_files(folder: Path, marker: Path, trained: Path) -> dict[str, Path]:
    """One file per payload format of a checkpoint a user could be handed."""
    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, Path] = {}
    for proto in range(6):
        out[f"pickle-{proto}"] = folder / f"p{proto}.pt"
        out[f"pickle-{proto}"].write_bytes(pickle.dumps(Payload(marker), protocol=proto))
    out["shell-pickle"] = folder / "shell.pt"
    out["shell-pickle"].write_bytes(pickle.dumps(ShellPayload(marker), protocol=2))
    state = real_state(trained)
    legacy = dict(state, base=dict(state["base"], payload=Payload(marker)))
    out["torch-legacy"] = folder / "legacy.pt"
    torch.save(legacy, out["torch-legacy"], _use_new_zipfile_serialization=False)
    out["torch-zip"] = folder / "zip.pt"
    torch.save({"format": checkpoint.FORMAT, "x": Payload(marker)}, out["torch-zip"])
    nested = dict(state, base=dict(state["base"]))
    nested["base"]["agent"] = dict(nested["base"]["agent"], evil=Payload(marker))
    out["under-base"] = folder / "under_base.pt"
    torch.save(nested, out["under-base"])
    relabel = dict(state, base=dict(state["base"]))
    transfer = dict(relabel["base"]["transfer"])
    transfer["relabeler"] = {"pool": [ShellPayload(marker)]}
    relabel["base"]["transfer"] = transfer
    out["under-relabeler"] = folder / "under_relabeler.pt"
    torch.save(relabel, out["under-relabeler"])
    return out


def test_the_inspector_names_entries_from_opcodes_without_unpickling(trained, tmp_path):
    marker = tmp_path / "ran"
    files = payload_files(tmp_path / "p", marker, trained)
    for proto in range(6):
        seen = inspect_refused(files[f"pickle-{proto}"])
        assert seen.readable and seen.marker is None
        assert seen.entries == [("(top level)", "io.open")], (proto, seen)
    assert inspect_refused(files["shell-pickle"]).entries == [("(top level)", "posix.system")]
    assert inspect_refused(files["torch-legacy"]).entries == [("base.payload", "io.open")]
    assert inspect_refused(files["torch-zip"]).entries == [("x", "io.open")]
    under = inspect_refused(files["under-base"])
    assert under.marker == checkpoint.FORMAT and under.entries == [("base.agent.evil", "io.open")]
    rel = inspect_refused(files["under-relabeler"]).entries
    assert rel == [("base.transfer.relabeler.pool[0]", "posix.system")]
    # a real checkpoint: every global it names is one a weights-only load allows
    ok = inspect_refused(trained / "checkpoints" / "latest.pt")
    assert ok.readable and ok.marker == checkpoint.FORMAT and ok.entries == []
    assert not marker.exists()


def test_the_legacy_reader_returns_the_object_record(tmp_path):
    f = tmp_path / "legacy.pt"
    torch.save({"a": 1, "b": [2.5, "x"]}, f, _use_new_zipfile_serialization=False)
    tree = read_tree(f)
    assert tree.get("a") == 1
    assert [*tree.get("b").items] == [2.5, "x"]
    first = pickle.loads(f.read_bytes()[:64].split(b".")[0] + b".")  # noqa: S301 (own bytes)
    assert first == LEGACY_MAGIC


@pytest.mark.parametrize("data", [b"", b"\x00" * 40, os.urandom(300), b"PK\x03\x04junk"])
def test_random_bytes_are_not_a_checkpoint(tmp_path, data):
    f = tmp_path / "x.pt"
    f.write_bytes(data)
    with pytest.raises(checkpoint.CheckpointError) as err:
        checkpoint.load(f)
    text = str(err.value)
    assert "not a checkpoint" in text or "not a readable drat checkpoint" in text, text
    assert "needs Python objects" not in text


def test_no_command_runs_a_payload(trained, tmp_path):
    marker = tmp_path / "ran"
    files = payload_files(tmp_path / "p", marker, trained)
    runner = CliRunner()
    for what, f in files.items():
        out = runner.invoke(main, ["eval", str(f)])
        assert out.exit_code == 2, (what, out.output)
        one_line(out.output)
        assert not marker.exists(), f"drat eval ran the {what} payload"
        run = tmp_path / f"run-{what}"
        shutil.copytree(trained, run)
        shutil.copy(f, run / "checkpoints" / "latest.pt")
        out = runner.invoke(main, ["train", "--resume", str(run), "run.iterations=3"])
        assert out.exit_code == 2, (what, out.output)
        text = one_line(out.output)
        assert "run arbitrary code" in text or "not a checkpoint" in text, text
        assert not marker.exists(), f"drat train --resume ran the {what} payload"
        out = runner.invoke(main, ["plot", str(run)])
        assert out.exit_code == 0, (what, out.output)
        assert not marker.exists(), f"drat plot ran the {what} payload"


@pytest.mark.processes
def test_a_sweep_resuming_a_run_with_a_payload_runs_nothing(trained, tmp_path):
    marker = tmp_path / "ran"
    files = payload_files(tmp_path / "p", marker, trained)
    sweep = tmp_path / "sweep"
    grid = ["--env", "point-robot", "--method", "air", "--seeds", "1", "--preset", "smoke"]
    run = sweep / "point-robot" / "air" / "seed0"
    run.parent.mkdir(parents=True)
    shutil.copytree(trained, run)
    (run / "config.yaml").write_text(
        (run / "config.yaml").read_text().replace("iterations: 2", "iterations: 3")
    )
    shutil.copy(files["under-relabeler"], run / "checkpoints" / "latest.pt")
    out = CliRunner().invoke(main, ["sweep", *grid, "--sweep-dir", str(sweep), "run.iterations=3"])
    assert out.exit_code == 2, out.output
    assert not marker.exists(), "the sweep's resume ran the payload"
    log = " ".join((sweep / "point-robot" / "air" / "seed0.log").read_text().split())
    assert "run arbitrary code" in log, log


def _rezip_with(path: Path, out: Path, mutate) -> None:
    """A copy of the zip checkpoint `path` whose data.pkl is `mutate(bytes)`."""
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename.endswith("/data.pkl"):
                data = mutate(data)
            dst.writestr(info, data)


def test_a_fuzzed_checkpoint_never_runs_code_and_is_refused_in_one_line(trained, tmp_path):
    """200 mutations of a real checkpoint: bytes of its pickle flipped, or entries replaced
    by payload objects. None runs anything; each load that fails is one CheckpointError
    (never another exception), and a sample goes through `drat eval` as a user would."""
    marker = tmp_path / "ran"
    latest = trained / "checkpoints" / "latest.pt"
    state = real_state(trained)
    rng = random.Random(0)
    runner = CliRunner()
    refused = 0
    for k in range(200):
        f = tmp_path / f"fuzz{k}.pt"
        if k % 2 == 0:

            def flip(data: bytes) -> bytes:
                b = bytearray(data)
                for _ in range(rng.randint(1, 8)):
                    b[rng.randrange(len(b))] = rng.randrange(256)
                return bytes(b)

            _rezip_with(latest, f, flip)
        else:
            tree = {**state, "base": dict(state["base"])}
            section = rng.choice(["agent", "transfer", "rng", "replay"])
            node = dict(tree["base"][section]) if isinstance(tree["base"][section], dict) else {}
            key = rng.choice(list(node) or ["x"])
            node[key] = rng.choice([Payload(marker), ShellPayload(marker)])
            tree["base"][section] = node
            buf = io.BytesIO()
            torch.save(tree, buf, _use_new_zipfile_serialization=bool(k % 3))
            f.write_bytes(buf.getvalue())
        try:
            rundir.load_checkpoint(f)
        except checkpoint.CheckpointError as exc:
            refused += 1
            assert "\n" not in str(exc).strip(), str(exc)
        assert not marker.exists(), f"mutation {k} ran its payload"
        if k % 20 == 1:
            out = runner.invoke(main, ["eval", str(f)])
            assert out.exit_code == 2, out.output
            one_line(out.output)
            assert not marker.exists()
    assert refused >= 100  # every payload mutation at least, and most flips


def test_yaml_and_json_beside_a_checkpoint_run_nothing(trained, tmp_path):
    """drat reads config.yaml (yaml.safe_load), metadata.json, sweep.json and progress.csv
    beside checkpoints; a YAML tag that would call a function is refused as bad YAML."""
    marker = tmp_path / "ran"
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    evil = f"!!python/object/apply:os.system ['touch {marker}']\n"
    (run / "config.yaml").write_text(evil + (run / "config.yaml").read_text())
    (run / "metadata.json").write_text('{"py/object": "os.system"}')
    runner = CliRunner()
    for args in (["train", "--resume", str(run), "run.iterations=3"], ["plot", str(run)]):
        runner.invoke(main, args)
        assert not marker.exists(), args
    out = runner.invoke(main, ["train", "--resume", str(run), "run.iterations=3"])
    assert out.exit_code == 2 and "Traceback" not in out.output, out.output
