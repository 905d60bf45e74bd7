"""One writer per dataset (docs/reliability.md §7): a second ingest, split or fit into the folder
a first one writes is refused at once naming it, the first completes, and a lock left by a
writer that is gone does not block the next run.

The first writer is a real second process running the real command; it holds its lock while it
waits at a gate (a file the test creates), so "the second starts while the first runs" does not
depend on timing.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from support import REPO
from support import model_fixtures as fx
from support.split_fixtures import build_dataset
from support.synthetic_trial import make_trial

from mmcd_data import schema
from mmcd_data.ingest.dataset import IngestConfig
from mmcd_data.ingest.dataset import run as ingest_run
from mmcd_data.inspect.verify import verify
from mmcd_data.io import writer_lock
from mmcd_data.io.writer_lock import LOCK_FILE, Holder, LockHeld
from mmcd_data.mcap.trial_io import write_trial
from mmcd_data.split import trials
from mmcd_model.training import train

ROOT = REPO
# Runs a CLI app with one library function made to wait for the gate file first:
# argv = module, function, gate, app module, command arguments...
GATED = """
import importlib, pathlib, sys, time
module, name, gate, app_module = sys.argv[1:5]
mod = importlib.import_module(module)
real = getattr(mod, name)
def gated(*args, **kwargs):
    deadline = time.monotonic() + 120
    while not pathlib.Path(gate).exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    return real(*args, **kwargs)
setattr(mod, name, gated)
sys.argv = [app_module] + sys.argv[5:]
importlib.import_module(app_module).app()
"""


def start_gated(
    tmp_path: Path, target: str, app_module: str, *args: str
) -> tuple[subprocess.Popen, Path]:
    module, name = target.rsplit(".", 1)
    gate = tmp_path / "gate"
    proc = subprocess.Popen(
        [sys.executable, "-c", GATED, module, name, str(gate), app_module, *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return proc, gate


def start_gated_ingest(tmp_path: Path, ds: Path) -> tuple[subprocess.Popen, Path]:
    """`mmcd-data ingest SRC --out DS` in a child held at its shard stage (SRC = tmp_path/src)."""
    target = "mmcd_data.ingest.dataset.build_shards"
    args = ("ingest", str(tmp_path / "src"), "--out", str(ds), "--no-progress")
    return start_gated(tmp_path, target, "cli.data", *args)


def wait_for_lock(folder: Path, proc: subprocess.Popen) -> Holder:
    """The first writer's holder record, once its lock is taken."""
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if (folder / LOCK_FILE).exists():
            holder = Holder.decode((folder / LOCK_FILE).read_bytes())
            if holder is not None:
                assert holder.pid == proc.pid
                return holder
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("the first writer never took its lock")


def refused_at_once(fn, folder: Path, first: Holder, command: str) -> str:
    """`fn` is refused while the first writer still holds `folder`: it did not wait for the lock
    to go (the first one holds it until the test opens its gate). No wall-clock bound: on a
    loaded machine the refusal may take a while to come, and that is not what is tested."""
    with pytest.raises(LockHeld) as e:
        fn()
    assert Holder.decode((folder / LOCK_FILE).read_bytes()) == first  # still the first one's
    message = str(e.value)
    assert "\n" not in message and command in message
    assert f"pid {first.pid}" in message and first.host in message and first.since in message
    return message


def finish(proc: subprocess.Popen, gate: Path) -> str:
    gate.touch()
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err
    return out


def write_sources(folder: Path, n: int = 2) -> None:
    for i in range(n):
        t = make_trial(
            n_frames=3,
            agents=("ego", "cav1"),
            trial_id=schema.trial_id("overtaking", i),
            scenario="overtaking",
            hazard=True,
        )
        write_trial(t, folder / f"{t.info.trial_id}.mcap")


def ingest(src: Path, out: Path):
    return ingest_run(IngestConfig(sources=(str(src),), out=str(out), progress=False))


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def leave_lock(folder: Path, pid: int, host: str | None = None) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    holder = Holder("mmcd-data ingest", host or socket.gethostname(), pid, "2020-01-01T00:00:00Z")
    (folder / LOCK_FILE).write_bytes(holder.encode())


def test_a_second_ingest_is_refused_naming_the_first_which_completes(tmp_path):
    write_sources(tmp_path / "src")
    ds = tmp_path / "ds"
    proc, gate = start_gated_ingest(tmp_path, ds)
    first = wait_for_lock(ds, proc)
    refused_at_once(lambda: ingest(tmp_path / "src", ds), ds, first, "mmcd-data ingest")
    assert "2 trials" in finish(proc, gate)
    assert verify(ds) == [] and not (ds / LOCK_FILE).exists()
    assert not list(ds.rglob("*.partial"))


def test_a_second_split_is_refused_and_so_is_an_ingest_during_a_split(tmp_path):
    ds = tmp_path / "ds"
    build_dataset(ds, {"overtaking": [True, False, True, False]})
    proc, gate = start_gated(
        tmp_path,
        "mmcd_data.split.cases.build_case",
        "cli.data",
        "split",
        str(ds),
        "--case",
        "A",
        "--train",
        "2",
        "--test",
        "2",
        "--no-probe",
    )
    first = wait_for_lock(ds, proc)
    cfg = trials.SplitConfig(dataset=ds, cases=("A",), train=2, test=2, probe=False)
    refused_at_once(lambda: trials.run(cfg), ds, first, "mmcd-data split")
    write_sources(tmp_path / "src")
    refused_at_once(lambda: ingest(tmp_path / "src", ds), ds, first, "mmcd-data split")
    finish(proc, gate)
    assert verify(ds) == [] and (ds / schema.CASES_DIR / "A" / "train").is_dir()
    assert not (ds / LOCK_FILE).exists()


def test_a_second_fit_into_one_run_folder_is_refused(tmp_path):
    case = fx.write_case(tmp_path, "A", trials=1, frames=4)
    preset = fx.tiny_preset(tmp_path / "tiny.toml", epochs=1)
    out = tmp_path / "run"
    proc, gate = start_gated(
        tmp_path,
        "mmcd_model.training.prepare.open_split",
        "cli.model",
        "fit",
        "--data",
        str(case),
        "--out",
        str(out),
        "--preset",
        str(preset),
        "--device",
        "cpu",
    )
    first = wait_for_lock(out, proc)
    cfg = train.fit_config(str(case), str(out), str(preset), device="cpu")
    refused_at_once(lambda: train.run(cfg), out, first, "mmcd-model fit")
    finish(proc, gate)
    assert (out / "best.pt").is_file() and not (out / LOCK_FILE).exists()


def test_a_lock_left_by_a_killed_writer_is_taken_over_with_a_note(tmp_path, capsys):
    write_sources(tmp_path / "src")
    ds = tmp_path / "ds"
    pid = dead_pid()
    leave_lock(ds, pid)
    report = ingest(tmp_path / "src", ds)
    assert len(report.trials) == 2 and verify(ds) == []
    err = capsys.readouterr().err
    assert "took over the writer lock" in err and f"pid {pid}" in err
    assert not (ds / LOCK_FILE).exists()


def test_a_sigkilled_writer_does_not_block_the_next_run(tmp_path):
    write_sources(tmp_path / "src")
    ds = tmp_path / "ds"
    proc, _gate = start_gated_ingest(tmp_path, ds)
    wait_for_lock(ds, proc)
    proc.kill()  # SIGKILL: nothing runs on the way out, the lock file stays
    proc.communicate()
    assert (ds / LOCK_FILE).exists()
    assert len(ingest(tmp_path / "src", ds).trials) == 2
    assert verify(ds) == []


def test_sigterm_releases_the_lock_and_leaves_no_partials(tmp_path):
    write_sources(tmp_path / "src")
    ds = tmp_path / "ds"
    proc, _gate = start_gated_ingest(tmp_path, ds)
    wait_for_lock(ds, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0 and "interrupted" in err
    assert not (ds / LOCK_FILE).exists() and not list(ds.rglob("*.partial"))


def test_a_live_or_foreign_holder_is_never_taken_over(tmp_path):
    write_sources(tmp_path / "src")
    leave_lock(tmp_path / "a", os.getpid())  # alive: this very process
    with pytest.raises(LockHeld, match=f"pid {os.getpid()}"):
        ingest(tmp_path / "src", tmp_path / "a")
    leave_lock(tmp_path / "b", dead_pid(), host="another-host")  # cannot tell: refused
    with pytest.raises(LockHeld, match="another-host"):
        ingest(tmp_path / "src", tmp_path / "b")
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / LOCK_FILE).write_text("")  # not a record: refused, naming the file
    with pytest.raises(LockHeld, match="remove the file"):
        ingest(tmp_path / "src", tmp_path / "c")
    # the refused runs touched nothing
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == [LOCK_FILE]


def test_the_lock_is_released_on_an_error_and_never_removes_another_writers(tmp_path):
    from mmcd_data.errors import UserError

    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "junk.txt").write_text("not a trial")
    with pytest.raises(UserError):
        ingest(tmp_path / "src", tmp_path / "ds")
    assert not (tmp_path / "ds" / LOCK_FILE).exists()
    lock = writer_lock.LocalLock(tmp_path / "x")
    lock.acquire(Holder.me("first"))
    other = Holder.me("second")
    (tmp_path / "x" / LOCK_FILE).write_bytes(other.encode())  # replaced behind its back
    lock.release()
    assert Holder.decode((tmp_path / "x" / LOCK_FILE).read_bytes()) == other


def test_the_record_is_strict_json_naming_the_holder(tmp_path):
    with writer_lock.held(tmp_path / "f", "mmcd-data ingest"):
        record = json.loads((tmp_path / "f" / LOCK_FILE).read_text())
    assert record["command"] == "mmcd-data ingest" and record["pid"] == os.getpid()
    assert record["host"] == socket.gethostname() and record["since"].endswith("Z")
    assert record["format"] == writer_lock.LOCK_FORMAT


def test_of_two_takers_of_a_gone_holders_lock_the_one_without_the_guard_is_refused(tmp_path):
    folder = tmp_path / "ds"
    dead = dead_pid()
    leave_lock(folder, dead)
    guard = folder / (LOCK_FILE + ".takeover")
    guard.write_bytes(Holder.me("mmcd-data split").encode())  # a live taker holds the guard
    with pytest.raises(LockHeld, match="another writer is taking over the lock"):
        writer_lock.lock_for(folder).acquire(Holder.me("mmcd-data ingest"))
    gone = Holder("mmcd-data split", socket.gethostname(), dead, "2020-01-01T00:00:00Z")
    guard.write_bytes(gone.encode())  # a guard left by a gone taker is cleared
    lock = writer_lock.lock_for(folder)
    assert isinstance(lock, writer_lock.LocalLock)
    assert lock.acquire(Holder.me("mmcd-data ingest")).pid == dead and not guard.exists()
    lock.release()
    assert not (folder / LOCK_FILE).exists()
