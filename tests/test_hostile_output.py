"""Hostile output paths: every verb that writes, pointed at what a hostile (or careless) user would give it.

Each case runs the real command line (``editfollower.cli.main``, in this process: the verbs check their outputs
before any work, so a refusal costs no training) and must end in exit status 2 with one ``error: <path>:
<problem>`` line, within a time limit (a FIFO opened for writing would block forever), with the hostile path
exactly as it was (a device, FIFO or socket never replaced, never written through) and nothing stray beside it.
Runs as root: an unwritable parent is one under a regular file, or under ``/proc`` (where not even root can make
a folder), not a ``chmod``.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from editfollower import bundled as bundled_package
from editfollower import cli
from editfollower.bundled import bundled
from editfollower.cli_commands import _benchmark_lock
from editfollower.core.errors import OutputError
from editfollower.core.files import LOCK_NAME, atomic_write, check_output, output_lock
from editfollower.data.store import write_events
from tests.helpers import make_event

TIME_LIMIT_S = 20
UNMAKEABLE = Path("/proc/editfollower-no-such-folder")  # mkdir fails here, for root too


@contextlib.contextmanager
def time_limit(seconds: int) -> Iterator[None]:
    """Raise TimeoutError in the test if the block runs longer than ``seconds`` (a hang fails, never blocks)."""

    def expire(signum, frame):
        raise TimeoutError(f"no answer within {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    """``editfollower ARGV`` in this process: (exit status, stdout, stderr); any exception fails the test."""
    capsys.readouterr()
    with time_limit(TIME_LIMIT_S):
        status = cli.main(argv)
    out, err = capsys.readouterr()
    return status, out, err


def tree(folder: Path) -> dict[str, str]:
    """Every path under ``folder`` and its file type (a stray or replaced path shows as a difference)."""
    return {str(p.relative_to(folder)): _kind(p) for p in folder.rglob("*")}


def _kind(path: Path) -> str:
    mode = os.lstat(path).st_mode
    kinds = (stat.S_ISLNK, "link"), (stat.S_ISCHR, "chr"), (stat.S_ISFIFO, "fifo"), (stat.S_ISSOCK, "sock")
    return next((name for test, name in kinds if test(mode)), "dir" if stat.S_ISDIR(mode) else "file")


def refused(argv: list[str], capsys, bad: Path | str, problem: str, watch: Path) -> str:
    """Run ``argv``; assert one clean error naming ``bad`` with ``problem``, and ``watch`` unchanged."""
    before = tree(watch)
    status, _, err = run_cli(argv, capsys)
    lines = err.strip().splitlines()
    assert status == 2, err
    assert len(lines) == 1 and lines[0].startswith(f"error: {bad}: "), err
    assert problem in lines[0], err
    assert tree(watch) == before, "a path appeared, vanished or was replaced"
    return lines[0]


@pytest.fixture(scope="module")
def spot(tmp_path_factory) -> Path:
    """A folder of hostile paths: a character device, a FIFO, a socket, a link to the device, a directory and a
    regular file, plus a tiny event store and a run folder."""
    root = tmp_path_factory.mktemp("spot")
    os.mknod(root / "dev", stat.S_IFCHR | 0o644, os.makedev(1, 3))  # /dev/null's numbers, as in the issue
    os.mkfifo(root / "fifo")
    server = socket.socket(socket.AF_UNIX)
    server.bind(str(root / "sock"))
    server.close()  # the socket file stays
    os.symlink(root / "dev", root / "link")
    (root / "adir").mkdir()
    (root / "afile").write_text("mine")
    write_events(root / "events.parquet", [make_event(f"test/rec/1-2/{i}", seed=i) for i in range(3)])
    return root


# every verb that writes, as (name, output kind, argv for an output path)
STORE = "{spot}/events.parquet"
MODEL = str(Path(bundled_package.__file__).parent / "models" / "edit_lstm_idm_headway.pt")
FILE_VERBS: dict[str, Callable[[str], list[str]]] = {
    "extract": lambda o: ["extract", "fhwa", "bundled", "-o", o, "--quiet"],
    "info --png": lambda o: ["info", STORE, "--png", o],
    "info --json": lambda o: ["info", STORE, "--json", o],
    "evaluate --json": lambda o: ["evaluate", MODEL, STORE, "--json", o],
    "export": lambda o: ["export", MODEL, "-o", o],
    "report -o": lambda o: ["report", "{spot}/adir", "-o", o],
    "report --markdown": lambda o: ["report", "{spot}/adir", "--markdown", o],
}
DIR_VERBS: dict[str, Callable[[str], list[str]]] = {
    "extract --parts": lambda o: ["extract", "fhwa", "bundled", "--parts", "-o", o, "--quiet"],
    "train": lambda o: ["train", STORE, "--model", "idm", "--courtesy", "none", "--out", o, "--quiet"],
    "benchmark": lambda o: ["benchmark", STORE, "--out", o, "--quiet"],
    "pipeline": lambda o: ["pipeline", "--out", o, "--quiet"],
    "controllability": lambda o: ["controllability", MODEL, STORE, "--out", o],
    "simulate": lambda o: ["simulate", MODEL, "--out", o, "--quiet"],
    "sumo": lambda o: ["sumo", MODEL, "--out", o],
}
# hostile path -> the problem its error must name
SPECIAL = {"dev": "is a character device", "fifo": "is a FIFO", "sock": "is a socket", "link": "is a character device"}


def argv_for(verbs: dict, verb: str, output: str, spot: Path) -> list[str]:
    return [a.format(spot=spot) for a in verbs[verb](output)]


@pytest.mark.parametrize("name", sorted(SPECIAL))
@pytest.mark.parametrize("verb", [*FILE_VERBS, *DIR_VERBS])
def test_a_device_fifo_or_socket_is_never_replaced(verb, name, spot, capsys):
    verbs = FILE_VERBS if verb in FILE_VERBS else DIR_VERBS
    bad = spot / name
    refused(argv_for(verbs, verb, str(bad), spot), capsys, bad, SPECIAL[name], spot)


@pytest.mark.parametrize("verb", list(FILE_VERBS))
def test_a_directory_where_a_file_is_wanted(verb, spot, capsys):
    refused(argv_for(FILE_VERBS, verb, str(spot / "adir"), spot), capsys, spot / "adir", "is a directory", spot)


@pytest.mark.parametrize("verb", list(DIR_VERBS))
def test_a_file_where_a_folder_is_wanted(verb, spot, capsys):
    problem = "is a file, not a"  # the parts directory says "not a parts directory"
    refused(argv_for(DIR_VERBS, verb, str(spot / "afile"), spot), capsys, spot / "afile", problem, spot)
    assert (spot / "afile").read_text() == "mine"


@pytest.mark.parametrize("verb", [*FILE_VERBS, *DIR_VERBS])
def test_a_parent_that_is_a_file(verb, spot, capsys):
    verbs = FILE_VERBS if verb in FILE_VERBS else DIR_VERBS
    bad = spot / "afile" / "deeper" / "out.x"
    refused(argv_for(verbs, verb, str(bad), spot), capsys, bad, f"cannot write here: {spot / 'afile'} is a file", spot)


@pytest.mark.parametrize("verb", [*FILE_VERBS, *DIR_VERBS])
def test_a_missing_parent_that_cannot_be_made(verb, spot, capsys):
    verbs = FILE_VERBS if verb in FILE_VERBS else DIR_VERBS
    bad = UNMAKEABLE / "out.x"
    refused(argv_for(verbs, verb, str(bad), spot), capsys, bad, "cannot write here (No such file or directory)", spot)


def test_a_missing_parent_is_made_and_written(spot, tmp_path, capsys):
    argv = ["info", str(spot / "events.parquet"), "--json", str(tmp_path / "a" / "b.json")]
    status, _, err = run_cli(argv, capsys)
    # the png goes beside the store: it is this case's only file there
    (spot / "events_summary.png").unlink()
    assert status == 0, err
    assert sorted(tree(tmp_path)) == ["a", "a/b.json"]


def test_a_verb_that_fails_after_its_check_leaves_no_folder_it_made(tmp_path, capsys):
    out = tmp_path / "new" / "run"
    argv = ["train", str(tmp_path / "no-such.parquet"), "--model", "idm", "--courtesy", "none", "--out", str(out)]
    status, _, err = run_cli(argv, capsys)
    assert status == 2 and "no-such.parquet" in err, err
    assert tree(tmp_path) == {}, "the run folder (or its lock) was left behind"


def test_export_into_a_directory_leaves_no_begin_graph_beside_it(spot, capsys):
    refused(["export", MODEL, "-o", str(spot / "adir")], capsys, spot / "adir", "is a directory", spot)
    assert not (spot / "adir.begin.onnx").exists()


def test_export_refuses_a_fifo_where_its_begin_graph_goes(tmp_path, capsys):
    os.mkfifo(tmp_path / "policy.begin.onnx")
    bad = tmp_path / "policy.begin.onnx"
    refused(["export", MODEL, "-o", str(tmp_path / "policy.onnx")], capsys, bad, "is a FIFO", tmp_path)


def test_an_output_that_is_its_input_is_refused(spot, capsys):
    store = spot / "events.parquet"
    refused(["info", str(store), "--png", str(store)], capsys, store, "is the input", spot)
    refused(["info", str(store), "--json", str(store)], capsys, store, "is the input", spot)
    line = refused(["evaluate", MODEL, str(store), "--json", str(store)], capsys, store, "is the input", spot)
    assert "overwritten" in line
    md = spot / "report.x"
    refused(["report", str(spot / "adir"), "-o", str(md), "--markdown", str(md)], capsys, md, "also the output", spot)


@pytest.mark.parametrize("verb", ["train", "benchmark", "controllability"])
def test_a_run_folder_inside_its_parts_directory_is_refused(verb, tmp_path, spot, capsys):
    parts = tmp_path / "parts"
    assert run_cli(["extract", "fhwa", "bundled", "--parts", "-o", str(parts), "--quiet"], capsys)[0] == 0
    out = parts / "run"
    argv = [str(parts) if a.endswith("events.parquet") else a for a in argv_for(DIR_VERBS, verb, str(out), spot)]
    refused(argv, capsys, out, f"is inside the input folder {parts}", tmp_path)


@pytest.fixture
def input_folder(tmp_path) -> Path:
    """Two FHWA pairs in a folder of their own (an input a rerun reads again)."""
    folder = tmp_path / "in"
    (folder / "HV").mkdir(parents=True)
    for name in ("run-1-veh-68-pair-100.csv", "run-1-veh-16-pair-18.csv"):
        shutil.copy(bundled("fhwa").path / "HV" / name, folder / "HV" / name)
    return folder


@pytest.mark.parametrize("parts", [False, True])
def test_an_output_inside_its_input_folder_is_refused(input_folder, parts, capsys):
    output = input_folder / "HV" / ("events" if parts else "events.parquet")
    argv = ["extract", "fhwa", str(input_folder), "-o", str(output), "--quiet", *(["--parts"] if parts else [])]
    line = refused(argv, capsys, output, f"is inside the input folder {input_folder}", input_folder.parent)
    assert "next read would take it for input" in line


def test_an_extract_overwriting_its_input_file_is_refused(input_folder, capsys):
    pair = input_folder / "HV" / "run-1-veh-68-pair-100.csv"
    text = pair.read_text()
    refused(["extract", "fhwa", str(pair), "-o", str(pair), "--quiet"], capsys, pair, "is the input", input_folder)
    assert pair.read_text() == text


def test_an_output_beside_its_input_folder_reads_the_same_on_a_rerun(input_folder, capsys):
    output = input_folder.parent / "events.parquet"
    first = run_cli(["extract", "fhwa", str(input_folder), "-o", str(output), "--quiet"], capsys)
    again = run_cli(["extract", "fhwa", str(input_folder), "-o", str(output), "--quiet"], capsys)
    assert first[0] == again[0] == 0
    assert first[1].split(" (")[0] == again[1].split(" (")[0]  # the same events, nothing of its own read
    pairs = {f"in/HV/{name}" for name in os.listdir(input_folder / "HV")}
    assert set(tree(input_folder.parent)) == {"events.parquet", "in", "in/HV", *pairs}


@pytest.mark.parametrize("verb", ["extract --parts", "train", "benchmark", "simulate"])
def test_a_second_writer_to_one_folder_is_refused_at_once(verb, tmp_path, spot, capsys):
    folder = tmp_path / "shared"
    with output_lock(folder):
        start = time.perf_counter()
        line = refused(argv_for(DIR_VERBS, verb, str(folder), spot), capsys, folder, "is writing here now", tmp_path)
        assert time.perf_counter() - start < 5
    assert f"(pid {os.getpid()})" in line
    assert tree(tmp_path) == {}, "the lock's folder and file are removed when it ends"


def test_two_parts_extractions_into_one_folder_race_cleanly(tmp_path):
    """Two real processes: the second is refused at once, or (started after the first ended) resumes it."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1] / "src"), "OMP_NUM_THREADS": "1"}
    argv = [sys.executable, "-m", "editfollower.cli", "extract", "fhwa", "bundled", "--parts", "-o", "parts", "-q"]
    runs = [subprocess.Popen(argv, cwd=tmp_path, env=env, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    try:
        ends = [(run.wait(timeout=60), run.stderr.read()) for run in runs]
    finally:
        for run in runs:
            run.kill()
            run.wait(timeout=10)
            run.stderr.close()
    assert all("Traceback" not in err for _, err in ends), ends
    assert sorted(status for status, _ in ends) in ([0, 0], [0, 2]), ends
    for status, err in ends:
        held = r"error: parts: another editfollower process( \(pid \d+\))? is writing here now: .*"
        assert status == 0 or re.fullmatch(held, err.strip()), err
    assert not (tmp_path / "parts" / LOCK_NAME).exists()


def test_a_second_single_file_extraction_to_one_store_is_refused(tmp_path, capsys):
    output = tmp_path / "events.parquet"
    with output_lock(tmp_path, name=f".{output.name}.lock"):
        argv = ["extract", "fhwa", "bundled", "-o", str(output), "--quiet"]
        refused(argv, capsys, tmp_path, "is writing here now", tmp_path)
    assert not output.exists()


def test_shards_share_a_benchmark_folder_and_an_unsharded_run_does_not(tmp_path):
    with _benchmark_lock(tmp_path, (1, 2)):
        with _benchmark_lock(tmp_path, (0, 2)):  # another shard of the same benchmark: side by side, as before
            pass
        for shard in [(1, 2), None]:  # the same shard twice; an unsharded benchmark into a folder shards write
            with pytest.raises(OutputError, match="is writing here now"), _benchmark_lock(tmp_path, shard):
                pass
    with _benchmark_lock(tmp_path, None), pytest.raises(OutputError, match="is writing here now"):  # noqa: SIM117
        with _benchmark_lock(tmp_path, (0, 2)):
            pass
    assert os.listdir(tmp_path) == []


def test_a_lock_of_a_killed_process_is_taken_over(tmp_path):
    code = (
        "import sys, time\nfrom editfollower.core.files import output_lock\n"
        f"with output_lock({str(tmp_path)!r}):\n    print('locked', flush=True)\n    time.sleep(60)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1] / "src")}
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert child.stdout.readline().strip() == "locked"
        with pytest.raises(OutputError, match=f"pid {child.pid}"), output_lock(tmp_path):
            pass
        child.kill()  # kill -9: the OS drops its flock, the lock file stays
        child.wait(timeout=10)
        assert (tmp_path / LOCK_NAME).exists()
        with output_lock(tmp_path):
            pass
    finally:
        child.kill()
        child.wait(timeout=10)
        child.stdout.close()
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("plant", ["fifo", "dir", "link"])
def test_a_planted_lock_file_is_refused_not_followed(plant, tmp_path, spot, capsys):
    folder = tmp_path / "run"
    folder.mkdir()
    lock = folder / LOCK_NAME
    {"fifo": os.mkfifo, "dir": os.mkdir, "link": lambda p: os.symlink(spot / "afile", p)}[plant](lock)
    argv = argv_for(DIR_VERBS, "train", str(folder), spot)
    refused(argv, capsys, lock, "cannot write here" if plant != "fifo" else "is not a regular file", tmp_path)
    assert (spot / "afile").read_text() == "mine"


def test_a_link_loop_and_a_trailing_slash_are_clean_errors(tmp_path, spot, capsys):
    os.symlink(tmp_path / "loop", tmp_path / "loop")
    store = str(spot / "events.parquet")
    refused(["info", store, "--json", str(tmp_path / "loop")], capsys, tmp_path / "loop", "cannot be checked", tmp_path)
    bad = f"{tmp_path}/new.json/"
    refused(["evaluate", MODEL, store, "--json", bad], capsys, bad, "is a directory: name a file", tmp_path)


def test_atomic_write_never_replaces_what_is_not_a_regular_file(spot):
    before = tree(spot)
    for name, problem in [*SPECIAL.items(), ("adir", "is a directory")]:
        with pytest.raises(OutputError, match=problem), time_limit(TIME_LIMIT_S):
            atomic_write(spot / name, lambda tmp: tmp.write_text("x"))
    with pytest.raises(OutputError, match="afile is a file, not a directory"):
        atomic_write(spot / "afile" / "x.json", lambda tmp: tmp.write_text("x"))
    assert tree(spot) == before


def test_check_output_allows_what_may_be_written(spot, tmp_path):
    assert check_output(spot / "afile") == spot / "afile"  # an old regular file: replaced atomically
    assert check_output(spot / "adir", "dir", files=["model.pt"]) == spot / "adir"
    assert check_output(tmp_path / "new" / "deeper", "dir") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # checked, not made
    os.mkfifo(spot / "adir" / "model.pt")
    try:
        with pytest.raises(OutputError, match="model.pt: is a FIFO"):
            check_output(spot / "adir", "dir", files=["model.pt"])
    finally:
        (spot / "adir" / "model.pt").unlink()
