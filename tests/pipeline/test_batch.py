"""Batch re-processing on Dask: equal to ``triscan reconstruct`` of each session alone, done
sessions skipped, a killed batch resumed, failures reported by name while the others go on."""

from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from cliutil import assert_one_line_error, triscan

from scanner.errors import InputError
from scanner.io.mesh_files import read_mesh
from scanner.io.ply import read_ply
from scanner.pipeline.batch import (
    MARKER,
    BatchJob,
    BatchOptions,
    batch_reconstruct,
    fingerprint,
)
from scanner.pipeline.job import Progress, Warned
from scanner.pipeline.reprocess import ReconstructOptions

SMALL = ["--sim", "--resolution", "320x240", "--no-progress"]


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two laser sessions and a structured-light one (different objects' seeds)."""
    folder = tmp_path_factory.mktemp("sessions")
    for name, extra in (("vase", ["--seed", "1", "--steps", "10"]),
                        ("jug", ["--seed", "2", "--steps", "8"]),
                        ("bust", ["--seed", "3", "--mode", "structured", "--steps", "2"])):
        proc = triscan("scan", *SMALL, *extra, "--session", name, "--out", f"{name}.ply",
                       cwd=folder)
        assert proc.returncode == 0, proc.stderr
    return folder


@pytest.fixture(scope="module")
def client():  # type: ignore[no-untyped-def]
    """A local Dask cluster of two worker processes, shared by the API tests."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as c:
        yield c


def _copy(sessions: Path, dest: Path, *names: str) -> list[Path]:
    out = []
    for name in names:
        shutil.copytree(sessions / name, dest / name)
        out.append(dest / name)
    return out


def test_the_batch_equals_reconstruct_of_each_session_alone(sessions: Path,
                                                             tmp_path: Path) -> None:
    names = ("vase", "jug", "bust")
    mesh = ["--mesh-depth", "6"]  # coarse meshes: the same either way, and quick
    proc = triscan("batch", "reconstruct", *(str(sessions / n) for n in names), "--mesh",
                   *mesh, "--out-dir", "out", "--workers", "2", "--no-progress", cwd=tmp_path,
                   timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "INFO" not in proc.stderr
    rows = list(csv.DictReader((tmp_path / "out" / "batch-summary.csv").open()))
    assert [r["name"] for r in rows] == list(names)
    assert {r["status"] for r in rows} == {"done"}
    assert len({r["worker"] for r in rows}) == 2, rows  # both worker processes took work
    assert "3 sessions: 3 done, 0 skipped" in proc.stdout
    for name, row in zip(names, rows, strict=True):
        alone = triscan("reconstruct", str(sessions / name), "--out", f"{name}.ply", "--mesh",
                        f"{name}.stl", *mesh, "--no-progress", cwd=tmp_path)
        assert alone.returncode == 0, alone.stderr
        a, b = read_ply(tmp_path / f"{name}.ply"), read_ply(tmp_path / "out" / name /
                                                            "reconstructed.ply")
        assert len(a) > 500 and int(row["points"]) == len(a)
        for field in ("points", "colors", "normals"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), (name, field)
        ma, mb = read_mesh(tmp_path / f"{name}.stl"), read_mesh(tmp_path / "out" / name /
                                                                "reconstructed.stl")
        assert int(row["faces"]) == len(mb.triangles)
        assert np.array_equal(ma.vertices, mb.vertices) and np.array_equal(ma.triangles,
                                                                           mb.triangles)
        assert (tmp_path / "out" / name / "reconstructed.html").is_file()
    assert not list((sessions / "vase").glob("reconstructed*"))  # nothing into the sessions


def test_done_sessions_are_skipped_and_a_killed_batch_resumes(sessions: Path, tmp_path: Path,
                                                              client) -> None:  # type: ignore[no-untyped-def]
    vase, jug = _copy(sessions, tmp_path, "vase", "jug")
    first = batch_reconstruct([vase, jug], client=client)
    assert [o.status for o in first.outcomes] == ["done", "done"]
    cloud = vase / "reconstructed.ply"  # no --out-dir: beside the session, as reconstruct
    assert cloud.is_file() and (vase / MARKER).is_file()
    before = cloud.stat().st_mtime_ns
    again = batch_reconstruct([vase, jug], client=client)
    assert [o.status for o in again.outcomes] == ["skipped", "skipped"]
    assert [o.points for o in again.outcomes] == [o.points for o in first.outcomes]
    assert cloud.stat().st_mtime_ns == before
    # A batch killed while writing jug: its half-built folder and outputs, no record.
    (jug / MARKER).unlink()
    (jug / ".batch-0123abcd").mkdir()
    (jug / ".batch-0123abcd" / "reconstructed.ply").write_bytes(b"ply\nformat asc")
    resumed = batch_reconstruct([vase, jug], client=client)
    assert [o.status for o in resumed.outcomes] == ["skipped", "done"]
    assert not list(jug.glob(".batch-*"))
    assert len(read_ply(jug / "reconstructed.ply")) == first.outcomes[1].points
    # Other settings, a changed calibration or more steps: done again.
    other = BatchOptions(reconstruct=ReconstructOptions(max_height_mm=40.0))
    changed = batch_reconstruct([vase, jug], other, client=client)
    assert [o.status for o in changed.outcomes] == ["done", "done"]
    assert changed.outcomes[0].points < first.outcomes[0].points
    stamp = fingerprint(vase, other)
    st = (vase / "steps.log").stat()  # rewritten (e.g. resumed): its time says so
    os.utime(vase / "steps.log", ns=(st.st_atime_ns, st.st_mtime_ns + 1000))
    assert fingerprint(vase, other) != stamp


def test_a_failing_session_is_named_and_the_others_go_on(sessions: Path, tmp_path: Path) -> None:
    _copy(sessions, tmp_path, "vase")
    broken = tmp_path / "broken"
    shutil.copytree(sessions / "jug", broken)
    (broken / "session.json").write_text('{"format": "triscan-session", "version": 2, "mode"')
    proc = triscan("batch", "reconstruct", "vase", "broken", "missing", "--workers", "1",
                   "--summary", "table.csv", "--no-progress", cwd=tmp_path, timeout=600)
    assert_one_line_error(proc, "2 of 3 sessions failed", "broken", "missing")
    assert "session.json is unreadable" in proc.stdout and "does not exist" in proc.stdout
    rows = {r["name"]: r for r in csv.DictReader((tmp_path / "table.csv").open())}
    assert rows["vase"]["status"] == "done" and int(rows["vase"]["points"]) > 500
    assert rows["broken"]["status"] == rows["missing"]["status"] == "failed"
    assert "\n" not in rows["broken"]["reason"] and "session.json" in rows["broken"]["reason"]
    assert not (broken / MARKER).exists() and not list(broken.glob("reconstructed*"))


def test_the_job_reports_each_session_and_stops(sessions: Path, tmp_path: Path,
                                                client) -> None:  # type: ignore[no-untyped-def]
    paths = _copy(sessions, tmp_path, "vase", "jug")
    events: list[object] = []
    job = BatchJob([paths[0], tmp_path / "nowhere", paths[1]],
                   BatchOptions(out_dir=tmp_path / "out"), client=client,
                   summary=tmp_path / "s.csv")
    job.subscribe(events.append)
    result = job.run()
    done = [e for e in events if isinstance(e, Progress)]
    assert [e.done for e in done] == [1, 2, 3] and {e.phase for e in done} == {
        "vase", "nowhere", "jug"}
    assert [e.message for e in events if isinstance(e, Warned)] == [
        f"session {tmp_path / 'nowhere'} does not exist"]
    assert [o.status for o in result.outcomes] == ["done", "failed", "done"]
    assert (tmp_path / "s.csv").read_text().count("\n") == 4
    # Stopped after the first session: the rest are not run, the summary says so.  More
    # sessions than the two workers hold in flight (two each), so some are still waiting
    # when the stop comes (with fewer, all may finish in the same poll: then nothing was
    # left to stop and the batch is complete).
    many = []
    for k in range(6):
        shutil.copytree(sessions / "vase", tmp_path / "many" / f"s{k}")
        many.append(tmp_path / "many" / f"s{k}")
    stopping = BatchJob(many, BatchOptions(out_dir=tmp_path / "out2"), client=client)
    stopping.subscribe(lambda e: stopping.stop() if isinstance(e, Progress) else None)
    partial = stopping.run()
    assert partial.stopped == "stopped by the user"
    assert partial.count("done") >= 1 and partial.count("not run") >= 2
    assert partial.count("done") + partial.count("not run") == len(many)
    for o in partial.outcomes:
        if o.status == "done":
            record = json.loads((tmp_path / "out2" / o.name / MARKER).read_text())
            assert record["points"] == result.outcomes[0].points == o.points


def test_batch_mistakes_are_one_line(sessions: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(sessions / "vase", a / "vase")
    shutil.copytree(sessions / "jug", b / "vase")
    proc = triscan("batch", "reconstruct", "a/vase", "b/vase", "--out-dir", "out",
                   "--no-progress", cwd=tmp_path)
    assert_one_line_error(proc, "would both write to")
    proc = triscan("batch", "reconstruct", "a/vase", "--scheduler", "tcp://127.0.0.1:9",
                   "--no-progress", cwd=tmp_path, timeout=120)
    assert_one_line_error(proc, "--scheduler tcp://127.0.0.1:9", "no Dask scheduler answered")
    proc = triscan("batch", "reconstruct", "a/vase", "--summary", "nowhere/t.csv", cwd=tmp_path)
    assert_one_line_error(proc, "--summary nowhere/t.csv", "does not exist")
    proc = triscan("batch", "reconstruct", "a/vase", "--stride", "2", "--workers", "1",
                   "--no-progress", cwd=tmp_path, timeout=600)
    assert_one_line_error(proc, "1 of 1 sessions failed")
    assert "are for structured sessions" in proc.stdout
    with pytest.raises(InputError, match="not several"):
        BatchJob([a / "vase"], workers=2, scheduler="tcp://x:1")
    with pytest.raises(InputError, match="mesh format"):
        BatchOptions(mesh="gltf")


def test_a_running_scheduler_is_used_by_address(sessions: Path, tmp_path: Path,
                                                client) -> None:  # type: ignore[no-untyped-def]
    address = client.scheduler.address  # as `dask scheduler` prints it
    proc = triscan("batch", "reconstruct", str(sessions / "jug"), "--scheduler", address,
                   "--out-dir", "out", "--no-progress", cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "1 session: 1 done" in proc.stdout and "on 2 workers" in proc.stdout
    row, = csv.DictReader((tmp_path / "out" / "batch-summary.csv").open())
    pids = set(client.run(os.getpid).values())
    assert int(row["worker"].rsplit(":", 1)[1]) in pids  # done by the cluster's workers
